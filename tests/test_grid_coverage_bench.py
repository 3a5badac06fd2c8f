"""benchmarks/grid_coverage.py: the shares it reports, on hand-made futures."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from grid_coverage import coverage  # noqa: E402

from fim_env.grid import GridSpec  # noqa: E402


def test_coverage_counts_endpoints_outside_clipped_and_edge_demos() -> None:
    grid = GridSpec(height=10, width=6, resolution=2.0, agent_cell=(2, 3))  # x from -5 to 15 m, y from -7 to 5 m
    t = np.linspace(0.2, 1.0, 10)[:, None]
    inside = np.hstack([8.0 * t, 0.0 * t])  # ends at x = 8 m, well inside
    beyond = np.hstack([40.0 * t, 0.0 * t])  # leaves the grid ahead
    to_edge = np.hstack([14.0 * t, 0.0 * t])  # ends in the last row
    got = coverage([inside, beyond, to_edge], grid, horizon=20)
    assert got["samples"] == 3 and got["cells"] == 60
    assert got["endpoint_outside"] == pytest.approx(1 / 3)
    assert got["demo_clipped"] == pytest.approx(1 / 3)
    assert got["demo_on_edge"] == pytest.approx(2 / 3)  # the clipped one ends on the edge too
    # a horizon too short for the path counts as clipped as well
    assert coverage([to_edge], grid, horizon=3)["demo_clipped"] == 1.0
