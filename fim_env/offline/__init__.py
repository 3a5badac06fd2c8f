"""Offline data from scenes: demonstrations as ``FiM-Grid-v0`` episodes, written as Minari datasets.

:mod:`fim_env.offline.demos` steps the env along a target's demonstration; :mod:`fim_env.offline.splits` draws
train / val / test splits; :mod:`fim_env.offline.minari_export` writes them (``fim data minari`` is its CLI).
Importing this package does not import minari (only :func:`export_minari` does).
"""

from fim_env.offline.demos import DemoEpisode, NoDemonstrationError, demo_actions, record_demo, stack_observations
from fim_env.offline.minari_export import ENV_KWARGS, MinariExport, SceneUnit, dataset_ids, export_minari, file_units
from fim_env.offline.splits import SPLITS, assign_splits, parse_fractions, split_sizes

__all__ = [
    "ENV_KWARGS",
    "SPLITS",
    "DemoEpisode",
    "MinariExport",
    "NoDemonstrationError",
    "SceneUnit",
    "assign_splits",
    "dataset_ids",
    "demo_actions",
    "export_minari",
    "file_units",
    "parse_fractions",
    "record_demo",
    "split_sizes",
    "stack_observations",
]
