"""plot_scene renders a PNG around the focal agent, headless."""

from __future__ import annotations

import numpy as np
from scene_factory import straight_scene


def test_plot_scene_writes_png_around_focal(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path))
    from fim_env.plotting import plot_scene

    scene = straight_scene(num_agents=4, heading=0.3)
    ax = plot_scene(scene, radius=40.0)
    out = tmp_path / "scene.png"
    ax.figure.savefig(out)
    assert out.stat().st_size > 1000
    centre = scene.positions[scene.focal_index, scene.current_index]
    assert np.allclose(ax.get_xlim(), (centre[0] - 40, centre[0] + 40))
    assert np.allclose(ax.get_ylim(), (centre[1] - 40, centre[1] + 40))
    assert ax.get_aspect() == 1.0


def test_plot_scene_other_target_and_existing_axes(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path))
    from matplotlib.figure import Figure

    from fim_env.plotting import plot_scene

    scene = straight_scene(num_agents=3)
    ax = Figure().add_subplot()
    assert plot_scene(scene, ax, show_future=False, target=2) is ax
    centre = scene.positions[2, scene.current_index]
    assert np.allclose(np.mean(ax.get_xlim()), centre[0]) and np.allclose(np.mean(ax.get_ylim()), centre[1])
    ax.figure.savefig(tmp_path / "other.png")
    assert (tmp_path / "other.png").stat().st_size > 1000


def test_plot_highway_scene(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path))
    from fim_env.plotting import plot_scene
    from fim_env.scenes.highway import HighwayConfig, generate_scenes

    scene = next(
        iter(generate_scenes(HighwayConfig(env_id="roundabout-v0", episode_seconds=6.0), seed=0, num_episodes=1))
    )
    ax = plot_scene(scene)
    ax.figure.savefig(tmp_path / "roundabout.png")
    assert (tmp_path / "roundabout.png").stat().st_size > 1000
