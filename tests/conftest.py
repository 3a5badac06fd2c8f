"""Shared fixtures: where the real sample data lives."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parent.parent


def shared_data_root() -> Path:
    """``$FIM_SHARED_DATA`` if set, else ``<repo root>/../shared/data``."""
    env = os.environ.get("FIM_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared real-data folder (``$FIM_SHARED_DATA`` or ``../shared/data``); skips if it is absent."""
    root = shared_data_root()
    if not root.is_dir():
        pytest.skip(f"shared data folder {root} not found (set FIM_SHARED_DATA)")
    return root


@pytest.fixture
def single_torch_thread(tmp_path, monkeypatch):
    """One intra-op torch thread for the test (restored after it), and a private matplotlib config folder."""
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path / "mpl"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
