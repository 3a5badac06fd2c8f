import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fim_env.grid import GridSpec, demo_path, occupancy_maps, rasterize_path

GRID = GridSpec(height=24, width=20, resolution=1.5)


def test_agent_cell_default_and_roundtrip():
    assert GRID.agent_cell == (6, 10)
    assert (GRID.metres_to_cells(np.zeros(2)) == [6, 10]).all()
    centres = GRID.cell_centres()
    assert centres.shape == (24, 20, 2)
    back = GRID.metres_to_cells(centres)
    ii, jj = np.meshgrid(np.arange(24), np.arange(20), indexing="ij")
    assert (back == np.stack([ii, jj], -1)).all()
    x0, x1, y0, y1 = GRID.extent
    assert x1 - x0 == pytest.approx(24 * 1.5) and y1 - y0 == pytest.approx(20 * 1.5)


def test_cells_to_metres_accepts_torch():
    cells = torch.tensor([[6, 10], [7, 11]])
    out = GRID.cells_to_metres(cells)
    assert isinstance(out, torch.Tensor)
    assert torch.allclose(out, torch.tensor([[0.0, 0.0], [1.5, 1.5]]))


@pytest.mark.parametrize("bad", [dict(height=0), dict(resolution=0.0), dict(agent_cell=(24, 0))])
def test_bad_grid(bad):
    with pytest.raises(ValueError):
        GridSpec(**{"height": 24, "width": 20, "resolution": 1.0, **bad})


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab - p))


coords = st.floats(-40.0, 40.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 12), st.just(2)), elements=coords))
def test_rasterized_path_is_8_connected_and_follows_trajectory(traj):
    path = rasterize_path(GRID, traj)
    assert len(path) >= 1 and (path[0] == GRID.agent_cell).all()
    steps = np.abs(np.diff(path, axis=0))
    assert (steps.max(axis=1, initial=1) == 1).all(), "consecutive cells must be distinct 8-neighbours"
    assert GRID.contains(path).all()
    poly = np.concatenate([np.zeros((1, 2)), traj])
    centres = GRID.cells_to_metres(path)
    half_diag = GRID.resolution * np.sqrt(2) / 2 + 1e-9
    for c in centres:  # every cell touches the polyline
        d = min(_seg_dist(c, poly[k], poly[k + 1]) for k in range(len(poly) - 1)) if len(poly) > 1 else 0
        assert d <= half_diag


def test_path_is_clipped_where_it_leaves_the_grid():
    traj = np.stack([np.linspace(1, 100, 50), np.zeros(50)], 1)
    path = rasterize_path(GRID, traj)
    assert path[-1, 0] == GRID.height - 1 and (path[:, 1] == 10).all()
    assert len(path) == GRID.height - GRID.agent_cell[0]


def test_demo_path_pads_with_stay_and_cuts_at_horizon():
    traj = np.stack([np.linspace(1.5, 6, 4), np.zeros(4)], 1)
    cells, length = demo_path(GRID, traj, horizon=10)
    assert cells.shape == (11, 2) and length == 4
    assert (cells[4:] == cells[4]).all()
    cells, length = demo_path(GRID, np.stack([np.linspace(1, 60, 40), np.zeros(40)], 1), horizon=5)
    assert cells.shape == (6, 2) and length == 5
    with pytest.raises(ValueError, match="horizon"):
        demo_path(GRID, traj, horizon=0)


def test_occupancy_centres_and_footprints():
    pos = np.array([[[0.0, 0.0], [3.0, 0.0]], [[0.0, 4.5], [100.0, 0.0]]])  # second agent leaves the grid
    valid = np.array([[True, True], [True, False]])
    occ = occupancy_maps(GRID, pos, valid)
    assert occ.shape == (2, 24, 20)
    assert occ[0].sum() == 2 and occ[0, 6, 10] and occ[0, 6, 13]
    assert occ[1].sum() == 1 and occ[1, 8, 10]
    fp = occupancy_maps(GRID, pos, valid, headings=np.zeros((2, 2)), sizes=np.array([[6.0, 2.0], [np.nan, np.nan]]))
    assert fp[1].sum() == 15  # a 6 m x 2 m box spans 5 cells of 1.5 m along x and 3 across (1 m half-width > 0.75)
    assert fp[1, 6:11, 9:12].all()
    assert fp[0, 8, 10] and fp[0].sum() > 2  # NaN size falls back to the centre cell
