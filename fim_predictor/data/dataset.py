"""A PyTorch ``Dataset`` over built shards, and the collate function that makes a :class:`Batch`."""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from fim_env.errors import FiMDataError
from fim_env.sample import SampleConfig, TargetSample
from fim_env.scenes.scene_io import check_npz_members
from fim_predictor.data.builder import FORMAT_VERSION, sample_config_from_dict

_STRING_FIELDS = ("scenario_id", "track_id", "source")


class ShardDataset(Dataset[TargetSample]):
    """Samples of a folder built by :func:`fim_predictor.data.builder.build_dataset`.

    Shards are opened lazily and the most recently used ``cache_shards`` are kept in memory, so each
    DataLoader worker reads only the shards its indices fall in.

    Args:
        root: The build folder (holding ``index.json``).
        shards: Restrict to these shard positions in the index (e.g. one rank's part under DDP).
        cache_shards: Shards kept in memory per process.

    Raises:
        FiMDataError: If the index is missing, unreadable, incomplete or of another format version; when a sample
            is read, if its shard is missing, truncated or damaged (naming the shard).
    """

    def __init__(self, root: str | Path, *, shards: list[int] | None = None, cache_shards: int = 4) -> None:
        self.root = Path(root)
        index_path = self.root / "index.json"
        if not index_path.exists():
            raise FiMDataError(
                index_path, "index.json", "a dataset folder made by `python -m fim_predictor.data build`"
            )
        try:
            index = json.loads(index_path.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as error:  # ValueError: bad JSON or UTF-8
            raise FiMDataError(index_path, "index.json", "valid JSON", str(error)) from error
        if not isinstance(index, dict):
            raise FiMDataError(index_path, "index.json", "a JSON object", type(index).__name__)
        if index.get("format_version") != FORMAT_VERSION:
            raise FiMDataError(index_path, "format_version", str(FORMAT_VERSION), str(index.get("format_version")))
        if not index.get("complete", False):
            raise FiMDataError(index_path, "complete", "a finished build (rerun the build command to resume it)")
        self.index = index
        try:
            self.config: SampleConfig = sample_config_from_dict(index["sample_config"])
            entries = index["shards"]
            chosen = [entries[k] for k in (shards if shards is not None else range(len(entries)))]
            self.shard_names = [str(entry["name"]) for entry in chosen]
            sizes = [entry["samples"] for entry in chosen]
        except (KeyError, TypeError, ValueError, IndexError) as error:
            found = f"{type(error).__name__}: {error}"
            raise FiMDataError(index_path, "index.json", "the index a build writes", found) from error
        if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in sizes):
            raise FiMDataError(index_path, "shards", "sample counts that are integers >= 0", str(sizes[:5]))
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._cache_size = max(1, cache_shards)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, index: int) -> TargetSample:
        shard, local = self._position(index)
        arrays = self._shard(shard)
        return TargetSample(**{name: arrays[name][local] for name in TargetSample.field_names()})

    def content_digest(self) -> str:
        """sha256 of every sample's fields, shard by shard in index order: equal for two builds of equal samples.

        The shards' file bytes would not do: a zip member records the time it was written. Two builds of one recipe
        on two machines can hold different samples (the building guide has a case), which this tells where a sample
        count may not.
        """
        digest = hashlib.sha256()
        for k in range(len(self.shard_names)):
            arrays = self._shard(k)
            for name in TargetSample.field_names():
                array = np.ascontiguousarray(arrays[name])  # (S, ...) per field
                digest.update(f"{name}:{array.dtype.str}:{array.shape}".encode())
                digest.update(array.tobytes())
        return digest.hexdigest()

    def locate(self, index: int) -> str:
        """Where sample ``index`` is stored, for messages: ``"<root>/shards/shard_00003.npz sample 5"``."""
        shard, local = self._position(index)
        return f"{self._shard_path(shard)} sample {local}"

    def _position(self, index: int) -> tuple[int, int]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        index = index % len(self)
        shard = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return shard, index - int(self._offsets[shard])

    def _shard_path(self, k: int) -> Path:
        return self.root / "shards" / f"{self.shard_names[k]}.npz"

    def _shard(self, k: int) -> dict[str, np.ndarray]:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        path = self._shard_path(k)
        try:
            check_npz_members(path)  # before np.load allocates the shapes the headers declare
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in TargetSample.field_names()}
        except Exception as error:  # noqa: BLE001 - zipfile, zlib and the npy header parser each raise their own
            found = f"{type(error).__name__}: {error}"
            raise FiMDataError(path, "shard", "a readable shard with every sample field (rebuild it)", found) from error
        expected = int(self._offsets[k + 1] - self._offsets[k])
        short = [name for name, array in arrays.items() if array.ndim == 0 or len(array) != expected]
        if short:
            raise FiMDataError(path, short[0], f"{expected} samples, as index.json says (rebuild the shard)")
        self._cache[k] = arrays
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays


@dataclass(frozen=True)
class BatchChecks:
    """What the values of a batch were found to be when it was collated, read on the host.

    :func:`collate_samples` records it (as ``Batch.checks``) while the tensors are still on the CPU, so the model's
    :func:`~fim_predictor.model.fim.check_batch` can reject a bad batch without reading a GPU tensor back (a
    host-device synchronisation on every step).

    Attributes:
        non_finite: The float fields holding NaN or inf, in field order (empty: all finite).
        target_observed: Whether agent 0 (the target) of every sample is observed at the current (last) step.
        demo_starts: The distinct first cells ``(i, j)`` of the demonstration paths, in sample order.
    """

    non_finite: tuple[str, ...]
    target_observed: bool
    demo_starts: tuple[tuple[int, int], ...]


@dataclass
class Batch:
    """A padded batch. ``B`` samples; agents and lane pieces are trimmed to the batch's largest counts.

    Tensor attributes mirror :class:`TargetSample` with a leading ``B`` axis; string fields are lists.

    ``checks`` (not a dataclass field) holds the :class:`BatchChecks` of :func:`collate_samples`, kept by
    :meth:`to` and :meth:`pin_memory`. A batch made otherwise, ``dataclasses.replace`` included, has none and is
    checked by reading its tensors. A batch changed in place after collation keeps its old checks: make a new one
    (``dataclasses.replace``) to have it checked again.
    """

    scenario_id: list[str]
    track_id: list[str]
    source: list[str]
    origin: torch.Tensor  # [B, 2] float64
    theta: torch.Tensor  # [B] float64
    agent_features: torch.Tensor  # [B, Na, Th, 6]
    agent_mask: torch.Tensor  # [B, Na, Th] bool
    agent_types: torch.Tensor  # [B, Na] long
    agent_count: torch.Tensor  # [B] long
    lane_features: torch.Tensor  # [B, Nm, Ns, 4]
    lane_types: torch.Tensor  # [B, Nm] long
    lane_intersection: torch.Tensor  # [B, Nm] bool
    lane_count: torch.Tensor  # [B] long
    future: torch.Tensor  # [B, Tf, 2]
    future_mask: torch.Tensor  # [B, Tf] bool
    long_future: torch.Tensor  # [B, Tl, 2]
    long_future_mask: torch.Tensor  # [B, Tl] bool
    demo_path: torch.Tensor  # [B, H_plan + 1, 2] long
    demo_length: torch.Tensor  # [B] long
    occupancy: torch.Tensor  # [B, T_ogm, H, W] bool

    def __post_init__(self) -> None:
        self.checks: BatchChecks | None = None

    def __len__(self) -> int:
        return len(self.scenario_id)

    def to(self, device: torch.device | str, *, non_blocking: bool = False) -> Batch:
        """The batch with every tensor moved to ``device`` (``non_blocking``: asynchronous from pinned memory)."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Batch:
        """The batch in page-locked memory (DataLoader's ``pin_memory=True`` calls this), for asynchronous copies."""
        return self._map(torch.Tensor.pin_memory)

    def _map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> Batch:
        moved = {f.name: (fn(v) if isinstance(v := getattr(self, f.name), torch.Tensor) else v) for f in fields(self)}
        out = Batch(**moved)
        out.checks = self.checks  # the same values, wherever they are
        return out


def batch_checks(batch: Batch) -> BatchChecks:
    """Read a batch's values into :class:`BatchChecks` (on a GPU batch: several host-device synchronisations)."""
    non_finite = tuple(
        f.name
        for f in fields(batch)
        if isinstance(value := getattr(batch, f.name), torch.Tensor)
        and value.is_floating_point()
        and not bool(torch.isfinite(value).all())
    )
    mask = batch.agent_mask
    observed = mask.ndim == 3 and mask.shape[1] > 0 and bool(mask[:, 0, -1].all())
    path = batch.demo_path
    starts = path[:, 0].tolist() if path.ndim == 3 and path.shape[1] > 0 and path.shape[2] == 2 else []
    return BatchChecks(non_finite, observed, tuple(dict.fromkeys((int(i), int(j)) for i, j in starts)))


def collate_samples(samples: list[TargetSample]) -> Batch:
    """Stack samples into a :class:`Batch`, trimming padding beyond the batch's largest agent/lane counts."""
    if not samples:
        raise ValueError("collate_samples needs at least one sample")
    na = max(1, max(int(s.agent_count) for s in samples))
    nm = max(1, max(int(s.lane_count) for s in samples))
    trim_agents = ("agent_features", "agent_mask", "agent_types")
    trim_lanes = ("lane_features", "lane_types", "lane_intersection")
    out: dict[str, object] = {}
    for name in TargetSample.field_names():
        if name in _STRING_FIELDS:
            out[name] = [str(getattr(s, name)) for s in samples]
            continue
        array = np.stack([getattr(s, name) for s in samples])
        if name in trim_agents:
            array = array[:, :na]
        elif name in trim_lanes:
            array = array[:, :nm]
        tensor = torch.from_numpy(np.ascontiguousarray(array))
        if tensor.dtype in (torch.int8, torch.int16, torch.int32):
            tensor = tensor.long()
        out[name] = tensor
    batch = Batch(**out)
    batch.checks = batch_checks(batch)  # on the CPU tensors: no device is read later for these checks
    return batch
