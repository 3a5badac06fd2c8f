"""Speed and memory of the FiM network against Vanilla (``reasoner="none"``), split by stage.

What it measures, on real highway-env samples (seed fixed; four envs, one target per scene):

* inference latency per scene at batch 1 and 32 (eval mode, ``torch.no_grad``, the model's eval rollouts
  ``qirl.num_rollouts_eval``), and a training step at batch 32 (train mode, forward + loss + backward + AdamW
  step, ``qirl.num_rollouts_train`` rollouts), FiM and Vanilla timed in alternating rounds in one process
  (medians; the per-round ratio's median is the figure to read on a shared machine);
* the split by stage, from ``torch.profiler`` and the ``record_function("fim/<stage>")`` scopes of
  :mod:`fim_predictor.model` (CPU time of each scope; on CUDA also the device time of the kernels it launched);
* peak memory of each configuration in a fresh subprocess (CPU: peak RSS from ``resource.getrusage``, and the RSS
  before the measured step; CUDA: ``torch.cuda.max_memory_allocated``);
* how inference cost grows with the number of agents and lane pieces (real samples, their agents / lane pieces
  repeated to reach the count), the grid ``H x W``, the plan horizon, ``L`` eval rollouts and ``K``.

Models: ``shipped`` = the config (and weights) of ``fim_predictor/assets/fim_highway.pt`` via
``load_predictor("default")``; ``paper`` = ``preset_config("highway")`` (hidden 128, 4 Mamba layers, ``L`` 64 / 256;
random weights). Vanilla is the same config with ``reasoner="none"`` and, where the anchor is built from GRTs, the
``cv`` anchor (the OGM head stays on, so Vanilla also builds the grid tokens), its weights copied from FiM wherever
the shapes match; ``vanilla-no-ogm`` (no grid at all) is timed too for context.

Usage::

    .venv/bin/python benchmarks/model_speed.py --threads 1 --out benchmarks/model_speed_cpu.md
    .venv/bin/python benchmarks/model_speed.py --quick                    # ~1-2 min on 2 cores
    .venv/bin/python benchmarks/model_speed.py --device cuda --out benchmarks/gpu_results.md

``--out FILE`` writes markdown to FILE and the raw figures to FILE with a ``.json`` suffix.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile, record_function

from benchmarks._common import HIGHWAY_ENVS, command_line, describe_machine, load_average, machine_info
from fim_env.sample import SampleConfig, build_sample
from fim_env.scenes.scene import Scene
from fim_predictor.data.dataset import Batch, collate_samples
from fim_predictor.data.presets import preset
from fim_predictor.model.config import FiMConfig, GridConfig, preset_config
from fim_predictor.model.fim import FiMModel

#: Stages in forward order (scopes ``fim/<name>``); ``mamba`` is nested in ``mode_decoder``.
STAGES = (
    "check_batch",
    "encoders",
    "grid_cross_attention",
    "reward_head",
    "irl_solve",
    "rollouts",
    "cross_attention_reasoner",
    "proposal_decoder",
    "clustering",
    "refinement",
    "mode_decoder",
    "mamba",
    "occupancy",
)
TRAIN_PHASES = ("forward", "loss", "backward", "optimizer")


# ------------------------------------------------------------------------------------------------ machine
def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (no-op on CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# --------------------------------------------------------------------------------------------------- data
def highway_scenes(num_scenes: int, *, seed: int = 0, episode_seconds: float = 8.0) -> list[Scene]:
    """``num_scenes`` highway-env scenes from the four envs in turn (episode ``e`` uses env ``e % 4``)."""
    from fim_env.scenes.highway import HighwayConfig, generate_many

    configs = [HighwayConfig(env_id=env, episode_seconds=episode_seconds) for env in HIGHWAY_ENVS]
    return generate_many(configs, seed=seed, num_scenes=num_scenes, workers=1)


def make_batch(scenes: Sequence[Scene], config: FiMConfig, base: SampleConfig, batch_size: int) -> Batch:
    """A batch of the first ``batch_size`` scenes' focal samples (scenes reused in turn if there are fewer)."""
    sample_config = config.sample_config(base)
    samples = [build_sample(s, int(s.target_indices[0]), sample_config) for s in scenes]
    return collate_samples([samples[i % len(samples)] for i in range(batch_size)])


def _repeat_rows(x: torch.Tensor, n: int, keep_first: bool) -> torch.Tensor:
    """``x [B, N, ...]`` -> ``[B, n, ...]`` by cycling rows (row 0 kept as it is when ``keep_first``)."""
    have = x.shape[1]
    if keep_first and have > 1:
        idx = torch.cat([torch.zeros(1, dtype=torch.long), 1 + torch.arange(n - 1) % (have - 1)])
    else:
        idx = torch.arange(n) % have
    return x[:, idx]


def pad_agents(batch: Batch, n: int) -> Batch:
    """The batch with exactly ``n`` agents per sample: the real agents (agent 0 = target) repeated in turn."""
    m = batch.agent_mask.any(dim=-1)  # [B, Na]
    feats, mask, types = batch.agent_features.clone(), batch.agent_mask.clone(), batch.agent_types.clone()
    for b in range(len(batch)):  # fill each sample's padded rows with its own observed agents
        valid = torch.nonzero(m[b]).flatten()
        idx = valid[torch.arange(feats.shape[1]) % len(valid)]
        feats[b], mask[b], types[b] = feats[b, idx], mask[b, idx], types[b, idx]
    return dataclasses.replace(
        batch,
        agent_features=_repeat_rows(feats, n, True),
        agent_mask=_repeat_rows(mask, n, True),
        agent_types=_repeat_rows(types, n, True),
        agent_count=torch.full_like(batch.agent_count, n),
    )


def pad_lanes(batch: Batch, n: int) -> Batch:
    """The batch with exactly ``n`` lane pieces per sample: the real pieces repeated in turn."""
    feats, types, inter = batch.lane_features.clone(), batch.lane_types.clone(), batch.lane_intersection.clone()
    for b in range(len(batch)):
        count = max(1, int(batch.lane_count[b]))
        idx = torch.arange(feats.shape[1]) % count
        feats[b], types[b], inter[b] = feats[b, idx], types[b, idx], inter[b, idx]
    return dataclasses.replace(
        batch,
        lane_features=_repeat_rows(feats, n, False),
        lane_types=_repeat_rows(types, n, False),
        lane_intersection=_repeat_rows(inter, n, False),
        lane_count=torch.full_like(batch.lane_count, n),
    )


def save_batch(batch: Batch, path: Path) -> None:
    """Store a batch for a subprocess (tensors and string lists only)."""
    torch.save({f.name: getattr(batch, f.name) for f in dataclasses.fields(batch)}, path)


def load_batch(path: Path) -> Batch:
    """Inverse of :func:`save_batch`."""
    return Batch(**torch.load(path, weights_only=True))


# ------------------------------------------------------------------------------------------------- models
def shipped_config() -> tuple[FiMConfig, dict[str, torch.Tensor]]:
    """The shipped checkpoint's config and state dict (``load_predictor("default")``)."""
    from fim_predictor.inference import load_predictor

    model, _ = load_predictor("default")
    return model.config, {k: v.clone() for k, v in model.state_dict().items()}


MODELS = ("shipped", "paper", "paper-L64")


def model_config(name: str) -> FiMConfig:
    """A model config by name (see :data:`MODELS`).

    ``"shipped"``: the checkpoint's config; ``"paper"``: ``preset_config("highway")``; ``"paper-L64"``: the same
    with 64 eval rollouts instead of 256 (= its training rollouts and Vanilla's 64 proposal queries), stated as
    such wherever it is reported.
    """
    if name == "shipped":
        return shipped_config()[0]
    if name == "paper":
        return preset_config("highway")
    if name == "paper-L64":
        config = preset_config("highway")
        return config.replace(qirl=dataclasses.replace(config.qirl, num_rollouts_eval=64))
    raise ValueError(f"unknown model {name!r} (one of {MODELS})")


def variant(config: FiMConfig, name: str) -> FiMConfig:
    """``fim`` (as given), ``vanilla`` (``reasoner="none"``) or ``vanilla-no-ogm`` (also ``use_ogm=False``).

    Without a reasoner there are no GRTs, so an anchor built from them (``grt``, ``blend``) becomes ``cv``, as in
    ``benchmarks/accuracy_highway.py``'s Vanilla (with ``decoder.lane_anchor``: constant speed along the lane).
    """
    if name == "fim":
        return config
    if name not in ("vanilla", "vanilla-no-ogm"):
        raise ValueError(f"unknown variant {name!r}")
    decoder = config.decoder
    if decoder.anchor in ("grt", "blend"):
        decoder = dataclasses.replace(decoder, anchor="cv")
    use_ogm = config.use_ogm and name == "vanilla"
    return config.replace(reasoner="none", use_ogm=use_ogm, decoder=decoder)


def transfer_weights(model: torch.nn.Module, state: dict[str, torch.Tensor] | None) -> int:
    """Copy every tensor of ``state`` whose name and shape match into ``model``; returns how many were copied."""
    if not state:
        return 0
    own = model.state_dict()
    same = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(same, strict=False)
    return len(same)


def build_model(
    config: FiMConfig, state: dict[str, torch.Tensor] | None, device: torch.device, seed: int = 0
) -> FiMModel:
    """A model (seeded initialisation, then the matching weights of ``state``) on ``device``, eval mode."""
    torch.manual_seed(seed)
    model = FiMModel(config)
    transfer_weights(model, state)
    return model.to(device).eval()


# ------------------------------------------------------------------------------------------------- timing
def inference_fn(model: FiMModel, batch: Batch) -> Callable[[], None]:
    """One eval-mode forward without gradients (rollouts from the model's fixed eval seed)."""

    def run() -> None:
        model.eval()
        with torch.no_grad():
            model(batch)

    return run


def train_step_fn(model: FiMModel, batch: Batch, lr: float = 1e-5) -> Callable[[], None]:
    """One training step: forward, loss, backward and an AdamW step (scopes ``bench/<phase>``)."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr)
    generator = torch.Generator(device=batch.agent_features.device).manual_seed(0)

    def run() -> None:
        model.train()
        with record_function("bench/forward"):
            out = model(batch, generator=generator)
        with record_function("bench/loss"):
            loss = model.loss(batch, out).total
        with record_function("bench/backward"):
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
        with record_function("bench/optimizer"):
            optimizer.step()

    return run


def time_interleaved(
    fns: dict[str, Callable[[], None]], *, rounds: int, device: torch.device, warmup: int = 1
) -> dict[str, list[float]]:
    """Seconds per call of each function, in alternating rounds (order reversed every other round)."""
    names = list(fns)
    for _ in range(warmup):
        for name in names:
            fns[name]()
    synchronize(device)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            synchronize(device)
            t0 = time.perf_counter()
            fns[name]()
            synchronize(device)
            times[name].append(time.perf_counter() - t0)
    return times


def summarize(times: dict[str, list[float]], per: int, reference: str | None = None) -> dict[str, dict[str, float]]:
    """Median / min ms per call and per scene (``per`` scenes a call), and the ratio to ``reference``.

    ``ratio`` is the median of the per-round ratios (robust to load that changes between rounds),
    ``ratio_of_medians`` the ratio of the medians.
    """
    out: dict[str, dict[str, float]] = {}
    for name, ts in times.items():
        row = {
            "median_ms": 1e3 * statistics.median(ts),
            "min_ms": 1e3 * min(ts),
            "per_scene_ms": 1e3 * statistics.median(ts) / per,
            "rounds": len(ts),
        }
        if reference is not None and reference in times and name != reference:
            ref = times[reference]
            row["ratio"] = statistics.median(a / b for a, b in zip(ts, ref, strict=True))
            row["ratio_of_medians"] = statistics.median(ts) / statistics.median(ref)
        out[name] = row
    return out


def stage_split(fn: Callable[[], None], device: torch.device, repeats: int = 2) -> dict[str, Any]:
    """Milliseconds per call spent in each ``fim/<stage>`` and ``bench/<phase>`` scope, from ``torch.profiler``.

    Returns:
        ``{"total_ms", "stages": {stage: ms}, "phases": {phase: ms}, "other_ms", "device_stages": {...}}``.
        ``stages`` hold CPU (wall) time of each scope; ``mode_decoder`` excludes the nested ``mamba``, so the
        stages are disjoint; they and the training phases after the forward (``loss``, ``backward``,
        ``optimizer``) sum to at most ``total_ms``, the rest is ``other_ms`` (glue between the scopes).
        On CUDA, ``device_stages`` / ``device_total_ms`` hold the kernel time launched inside each scope.
    """
    fn()  # warm-up outside the profiler
    synchronize(device)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        for _ in range(repeats):
            with record_function("bench/total"):
                fn()
                synchronize(device)
    cpu: dict[str, float] = {}
    dev: dict[str, float] = {}
    for event in prof.events():
        name = event.name
        if not (name.startswith("fim/") or name.startswith("bench/")):
            continue
        if getattr(event, "device_type", None) is not None and str(event.device_type) != "DeviceType.CPU":
            continue  # the GPU-side copy of a user annotation
        cpu[name] = cpu.get(name, 0.0) + event.cpu_time_total / 1e3 / repeats
        dev[name] = dev.get(name, 0.0) + float(getattr(event, "device_time_total", 0.0)) / 1e3 / repeats

    def split(times: dict[str, float]) -> dict[str, float]:
        stages = {s: times[f"fim/{s}"] for s in STAGES if f"fim/{s}" in times}
        if "mode_decoder" in stages and "mamba" in stages:
            stages["mode_decoder"] = max(0.0, stages["mode_decoder"] - stages["mamba"])
        return stages

    stages = split(cpu)
    total = cpu.get("bench/total", 0.0)
    result: dict[str, Any] = {
        "total_ms": total,
        "stages": stages,
        "phases": {p: cpu[f"bench/{p}"] for p in TRAIN_PHASES if f"bench/{p}" in cpu},
        "other_ms": total - sum(stages.values()) - sum(cpu.get(f"bench/{p}", 0.0) for p in TRAIN_PHASES[1:]),
    }
    if device.type == "cuda":
        result["device_stages"] = split(dev)
        result["device_total_ms"] = dev.get("bench/total", 0.0)
    return result


# ------------------------------------------------------------------------------------------------- memory
def _child_memory(spec: dict[str, Any]) -> dict[str, Any]:
    """Run in a fresh process: build the model and batch, one warm-up and one measured call; report memory."""
    torch.set_num_threads(int(spec["threads"]))
    device = torch.device(spec["device"])
    config = variant(model_config(spec["model"]), spec["variant"])
    state = shipped_config()[1] if spec["model"] == "shipped" else None
    model = build_model(config, state, device)
    batch = load_batch(Path(spec["batch_file"]))
    batch = collate_like(batch, int(spec["batch_size"])).to(device)
    fn = inference_fn(model, batch) if spec["mode"] == "infer" else train_step_fn(model, batch)
    reset = reset_peak_rss()  # Linux: VmHWM restarts from the current RSS
    rss_before = current_rss_mb()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    fn()
    fn()
    synchronize(device)
    peak = peak_rss_mb()
    out: dict[str, Any] = {
        "peak_rss_mb": peak,
        "rss_before_mb": rss_before,
        "increase_mb": peak - rss_before if reset else float("nan"),
        "peak_source": "VmHWM after clear_refs" if reset else "getrusage ru_maxrss (includes the setup)",
        "getrusage_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if device.type == "cuda":
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
        out["cuda_base_mb"] = base / 2**20
    return out


def _status_mb(key: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024  # kB -> MB
    except OSError:
        pass
    return None


def reset_peak_rss() -> bool:
    """Restart the kernel's peak-RSS counter (``VmHWM``) from the current RSS; False where that is not possible."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return _status_mb("VmHWM") is not None


def current_rss_mb() -> float:
    """Resident set size now (MB; ``getrusage``'s peak where ``/proc`` is missing)."""
    now = _status_mb("VmRSS")
    return now if now is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def peak_rss_mb() -> float:
    """Peak resident set size (MB): ``VmHWM`` (since the last :func:`reset_peak_rss`), else ``ru_maxrss``.

    ``ru_maxrss`` alone is not enough after ``fork`` + ``exec``: Linux carries the parent's peak into the child.
    """
    hwm = _status_mb("VmHWM")
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def collate_like(batch: Batch, size: int) -> Batch:
    """The first ``size`` samples of ``batch`` (cycled when it holds fewer)."""
    idx = torch.arange(size) % len(batch)
    values = {}
    for f in dataclasses.fields(batch):
        v = getattr(batch, f.name)
        values[f.name] = v[idx] if isinstance(v, torch.Tensor) else [v[i] for i in idx.tolist()]
    return Batch(**values)


def peak_memory(spec: dict[str, Any], timeout: float = 300.0) -> dict[str, Any]:
    """Memory of one configuration, measured in a fresh subprocess (see :func:`_child_memory`)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child-memory", json.dumps(spec)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"rc {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------------- sweeps
def _same(batch: Batch) -> Batch:
    return batch


def sweep_points(config: FiMConfig, quick: bool) -> list[tuple[str, Any, FiMConfig, Callable[[Batch], Batch] | None]]:
    """``(parameter, value, config, batch transform)`` of every scaling point (``None``: rebuild the samples)."""
    g, q, d = config.grid, config.qirl, config.decoder
    pts: list[tuple[str, Any, FiMConfig, Callable[[Batch], Batch] | None]] = []
    for n in (8, 32) if quick else (8, 16, 32, 64):
        pts.append(("agents", n, config, lambda b, n=n: pad_agents(b, n)))
    for n in (16, 64) if quick else (16, 48, 96, 192):
        pts.append(("lanes", n, config, lambda b, n=n: pad_lanes(b, n)))
    for side in (16, 32) if quick else (16, 24, 32, 48, 64):
        grid = GridConfig(
            height=side,
            width=side,
            resolution=g.resolution,
            plan_horizon=g.plan_horizon,
            layers=g.layers,
            distance_bias=g.distance_bias,
        )
        pts.append(("grid H*W", side * side, config.replace(grid=grid), None))
    for horizon in (15, 30) if quick else (15, 30, 45, 60):
        grid = dataclasses.replace(g, plan_horizon=horizon)
        pts.append(("plan horizon", horizon, config.replace(grid=grid), None))
    for n in (16, 64) if quick else (16, 64, 256, 1024):
        pts.append(("L eval rollouts", n, config.replace(qirl=dataclasses.replace(q, num_rollouts_eval=n)), _same))
    for k in (3, 6) if quick else (3, 6, 12):
        pts.append(("K modes", k, config.replace(decoder=dataclasses.replace(d, num_modes=k)), _same))
    return pts


def run_sweeps(
    config: FiMConfig,
    state: dict[str, torch.Tensor] | None,
    scenes: Sequence[Scene],
    base: SampleConfig,
    *,
    batch_size: int,
    rounds: int,
    device: torch.device,
    quick: bool,
    params: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Inference ms per scene of FiM and Vanilla at each scaling point (interleaved rounds, medians)."""
    rows = []
    base_batch = make_batch(scenes, config, base, batch_size)
    for param, value, cfg, transform in sweep_points(config, quick):
        if params is not None and param not in params:
            continue
        if transform is None:
            batch = make_batch(scenes, cfg, base, batch_size)
        else:
            batch = transform(base_batch)
        batch = batch.to(device)
        variants = ("fim",) if param in ("L eval rollouts", "plan horizon") else ("fim", "vanilla")
        fns = {v: inference_fn(build_model(variant(cfg, v), state, device), batch) for v in variants}
        summary = summarize(time_interleaved(fns, rounds=rounds, device=device), len(batch), "vanilla")
        rows.append(
            {
                "parameter": param,
                "value": value,
                "agents": int(batch.agent_features.shape[1]),
                "lanes": int(batch.lane_features.shape[1]),
                "fim_ms_per_scene": summary["fim"]["per_scene_ms"],
                "vanilla_ms_per_scene": summary.get("vanilla", {}).get("per_scene_ms"),
                "ratio": summary["fim"].get("ratio"),
                "load_average": load_average(),
            }
        )
    return rows


# ------------------------------------------------------------------------------------------- before / after
def _two_solve_nll(
    reward: torch.Tensor, solved: Any, *, demo_path: torch.Tensor, demo_length: torch.Tensor | None = None
):
    """The QIRL head's NLL as it was before the shared solve: ``maxent_irl_loss`` solves the reward again."""
    from fim_irl import maxent_irl_loss

    return maxent_irl_loss(
        reward,
        demo_path=demo_path,
        start=solved.start,
        horizon=solved.horizon,
        demo_length=demo_length,
        reduction="none",
    )


def with_two_solves(fn: Callable[[], None]) -> Callable[[], None]:
    """``fn`` run with the QIRL head's previous IRL path (one soft VI for the NLL, another for the rollouts)."""
    from fim_predictor.model import qirl_head

    def run() -> None:
        shared = qirl_head.solved_irl_nll
        qirl_head.solved_irl_nll = _two_solve_nll
        try:
            fn()
        finally:
            qirl_head.solved_irl_nll = shared

    return run


def shared_solve_ab(
    model: FiMModel, batch: Batch, *, rounds: int, train_rounds: int, device: torch.device
) -> dict[str, Any]:
    """FiM with the shared IRL solve against the previous two-solve path, interleaved (inference and training)."""
    import copy

    out: dict[str, Any] = {"batch": len(batch)}
    infer = inference_fn(model, batch)
    times = time_interleaved({"shared": infer, "two solves": with_two_solves(infer)}, rounds=rounds, device=device)
    out["inference"] = summarize(times, len(batch), "shared")
    a, b = copy.deepcopy(model), copy.deepcopy(model)  # same weights; each steps its own copy
    fns = {"shared": train_step_fn(a, batch), "two solves": with_two_solves(train_step_fn(b, batch))}
    out["train"] = summarize(time_interleaved(fns, rounds=train_rounds, device=device), len(batch), "shared")
    out["load_average"] = load_average()
    return out


# ------------------------------------------------------------------------------------------------ components
def component_speed(device: torch.device, *, rounds: int = 5, quick: bool = False) -> list[dict[str, Any]]:
    """The IRL engine and the Mamba stack alone on ``device`` (for GPUs, where irl_speed / mamba_speed do not run).

    fim_irl: batch 32, horizon 30, 9 moves, rewards N(0, 1) (seed 0): soft value iteration, state visitation,
    ``maxent_irl_loss`` forward + backward, 64 rollouts. Mamba: ``benchmarks/mamba_speed.py``'s configuration
    (4 layers, d_model 128, d_state 16, batch 384, sequence 62), forward without gradients and forward + backward,
    chunked scan against the step-by-step reference. Median ms of ``rounds`` calls after one warm-up.
    """
    from fim_irl import maxent_irl_loss, sample_rollouts, soft_value_iteration, state_visitation
    from fim_predictor.model.mamba import Mamba, MambaConfig

    def median_ms(fn: Callable[[], object]) -> float:
        fn()
        synchronize(device)
        ts = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            fn()
            synchronize(device)
            ts.append(time.perf_counter() - t0)
        return 1e3 * statistics.median(ts)

    rows: list[dict[str, Any]] = []
    gen = torch.Generator().manual_seed(0)
    for side in (32,) if quick else (32, 64):
        reward = torch.randn(32, side, side, generator=gen).to(device)
        start = torch.tensor([side // 4, side // 2], device=device).expand(32, 2)
        ii = (start[:, :1] + torch.arange(31, device=device)).clamp(max=side - 1)  # [32, 31], straight ahead
        demo = torch.stack([ii, start[:, 1:].expand(32, 31)], dim=-1)  # [32, 31, 2]
        solved = soft_value_iteration(reward, horizon=30, start=start)
        rollout_gen = torch.Generator(device=device).manual_seed(0)
        r = reward.clone().requires_grad_(True)
        fns: dict[str, Callable[[], object]] = {
            "soft VI": lambda reward=reward, start=start: soft_value_iteration(reward, horizon=30, start=start),
            "visitation": lambda solved=solved: state_visitation(solved),
            "loss fwd+bwd": lambda r=r, demo=demo, start=start: maxent_irl_loss(
                r, demo_path=demo, start=start, horizon=30
            ).backward(),
            "64 rollouts": lambda solved=solved, g=rollout_gen: sample_rollouts(solved, num_samples=64, generator=g),
        }
        for what, fn in fns.items():
            rows.append({"component": f"fim_irl {side}x{side}, batch 32, T 30", "what": what, "ms": median_ms(fn)})
    torch.manual_seed(0)
    batch, seq = (96, 62) if quick else (384, 62)
    for scan in ("chunked", "sequential"):
        model = Mamba(MambaConfig(d_model=128, n_layers=4, d_state=16, scan=scan)).to(device)
        x = torch.randn(batch, seq, 128, device=device)
        xg = x.clone().requires_grad_(True)

        def forward(model: Mamba = model, x: torch.Tensor = x) -> None:
            with torch.no_grad():
                model(x)

        def step(model: Mamba = model, x: torch.Tensor = xg) -> None:
            model(x).pow(2).mean().backward()

        what = f"Mamba 4 x d128, batch {batch}, L {seq}, scan {scan}"
        rows.append({"component": what, "what": "forward (no grad)", "ms": median_ms(forward)})
        rows.append({"component": what, "what": "forward + backward", "ms": median_ms(step)})
    return rows


# -------------------------------------------------------------------------------------------------- study
@dataclasses.dataclass
class StudyOptions:
    """What :func:`run_study` runs.

    Attributes:
        device: ``cpu`` or ``cuda``.
        models: Model configs (``shipped``, ``paper``).
        variants: Variants compared (:func:`variant`); ``vanilla`` is the reference of the ratios.
        batch_sizes: Inference batch sizes.
        train_batch: Training-step batch size.
        rounds: Interleaved timing rounds per comparison (inference).
        train_rounds: Rounds for the training step.
        sweep_batch: Batch size of the scaling sweeps (0: skip them).
        sweep_rounds: Rounds per sweep point.
        sweep_params: Parameters to sweep (None: all of :func:`sweep_points`).
        memory: Measure peak memory in subprocesses.
        components: Also time the IRL engine and the Mamba stack alone (:func:`component_speed`).
        ab: Time the shared IRL solve against the previous two-solve path (:func:`shared_solve_ab`), first model.
        quick: Fewer points and rounds.
        num_scenes: highway-env scenes generated (samples are reused cyclically beyond that).
        seed: Scene seed.
    """

    device: str = "cpu"
    models: tuple[str, ...] = ("shipped", "paper")
    variants: tuple[str, ...] = ("fim", "vanilla", "vanilla-no-ogm")
    batch_sizes: tuple[int, ...] = (1, 32)
    train_batch: int = 32
    rounds: int = 7
    train_rounds: int = 3
    sweep_batch: int = 8
    sweep_rounds: int = 3
    sweep_params: tuple[str, ...] | None = None
    memory: bool = True
    components: bool = False
    ab: bool = True
    quick: bool = False
    num_scenes: int = 32
    seed: int = 0


def compare(
    config: FiMConfig,
    state: dict[str, torch.Tensor] | None,
    scenes: Sequence[Scene],
    base: SampleConfig,
    opts: StudyOptions,
) -> dict[str, Any]:
    """Inference at each batch size and a training step: interleaved timings and stage splits."""
    device = torch.device(opts.device)
    variants = opts.variants
    models = {v: build_model(variant(config, v), state, device) for v in variants}
    result: dict[str, Any] = {"inference": {}, "train": {}}
    biggest = max(max(opts.batch_sizes), opts.train_batch)
    full = make_batch(scenes, config, base, biggest)
    for bs in opts.batch_sizes:
        batch = collate_like(full, bs).to(device)
        load0 = load_average()
        times = time_interleaved(
            {v: inference_fn(m, batch) for v, m in models.items()}, rounds=opts.rounds, device=device
        )
        entry = {
            "timing": summarize(times, bs, "vanilla"),
            "stages": {v: stage_split(inference_fn(m, batch), device) for v, m in models.items()},
            "load_average": [load0, load_average()],
        }
        result["inference"][bs] = entry
    batch = collate_like(full, opts.train_batch).to(device)
    import copy

    train_models = {v: copy.deepcopy(models[v]) for v in variants}
    fns = {v: train_step_fn(m, batch) for v, m in train_models.items()}
    load0 = load_average()
    times = time_interleaved(fns, rounds=opts.train_rounds, device=device)
    result["train"] = {
        "batch": opts.train_batch,
        "timing": summarize(times, opts.train_batch, "vanilla"),
        "stages": {v: stage_split(fn, device, repeats=1) for v, fn in fns.items()},
        "load_average": [load0, load_average()],
    }
    return result


def run_study(
    opts: StudyOptions,
    *,
    scenes: Sequence[Scene] | None = None,
    configs: dict[str, tuple[FiMConfig, dict[str, torch.Tensor] | None, SampleConfig]] | None = None,
) -> dict[str, Any]:
    """The whole study (every model in ``opts.models``, or the given ``configs``); JSON-able figures."""
    device = torch.device(opts.device)
    t0 = time.perf_counter()
    results: dict[str, Any] = {"machine": machine_info(device), "options": dataclasses.asdict(opts), "models": {}}
    if scenes is None:
        scenes = highway_scenes(opts.num_scenes, seed=opts.seed)
    results["scenes"] = len(scenes)
    if configs is None:
        configs = {}
        for name in opts.models:
            if name == "shipped":
                cfg, state = shipped_config()
                base = dataclasses.replace(preset("highway"), max_agents=16, max_lanes=48)  # configs/highway.yaml
                configs[name] = (cfg, state, base)
            else:  # paper-size presets: random weights
                configs[name] = (model_config(name), None, preset("highway"))
    tmp = Path(tempfile.mkdtemp(prefix="fim_model_speed_"))
    for name, (cfg, state, base) in configs.items():
        entry = compare(cfg, state, scenes, base, opts)
        entry["config"] = {
            "hidden": cfg.hidden_size,
            "grid": [cfg.grid.height, cfg.grid.width],
            "plan_horizon": cfg.grid.plan_horizon,
            "rollouts_train": cfg.qirl.num_rollouts_train,
            "rollouts_eval": cfg.qirl.num_rollouts_eval,
            "K": cfg.decoder.num_modes,
            "head": f"{cfg.decoder.head} x{cfg.decoder.mamba_layers}",
            "context_layers": cfg.encoder.context_layers,
        }
        if opts.memory:
            batch_file = tmp / f"{name}.pt"
            save_batch(make_batch(scenes, cfg, base, max(max(opts.batch_sizes), opts.train_batch)), batch_file)
            mem = {}
            for v in ("fim", "vanilla"):
                for mode, bs in [("infer", b) for b in opts.batch_sizes] + [("train", opts.train_batch)]:
                    spec = {
                        "model": name,
                        "variant": v,
                        "mode": mode,
                        "batch_size": bs,
                        "batch_file": str(batch_file),
                        "device": opts.device,
                        "threads": torch.get_num_threads(),
                    }
                    mem[f"{v}/{mode}/{bs}"] = peak_memory(spec)
            entry["memory"] = mem
        if opts.ab and name == next(iter(configs)) and cfg.reasoner == "qirl":
            bs = max(opts.batch_sizes)
            entry["shared_solve_ab"] = shared_solve_ab(
                build_model(cfg, state, device),
                collate_like(make_batch(scenes, cfg, base, bs), bs).to(device),
                rounds=opts.rounds,
                train_rounds=opts.train_rounds,
                device=device,
            )
        if opts.sweep_batch > 0 and name == next(iter(configs)):
            entry["sweeps"] = run_sweeps(
                cfg,
                state,
                scenes,
                base,
                batch_size=opts.sweep_batch,
                rounds=opts.sweep_rounds,
                device=device,
                quick=opts.quick,
                params=opts.sweep_params,
            )
        results["models"][name] = entry
    if opts.components:
        results["components"] = component_speed(device, quick=opts.quick)
    results["seconds"] = time.perf_counter() - t0
    results["machine"]["load_average_end"] = load_average()
    return results


# ----------------------------------------------------------------------------------------------- markdown
def _f(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def to_markdown(results: dict[str, Any], command: str = "") -> str:
    """The study's figures as markdown tables."""
    m = results["machine"]
    lines = [
        f"### FiM vs Vanilla speed ({m['device']})",
        "",
        f"{m['date']}, {describe_machine(m)}; {results['scenes']} highway-env scenes "
        f"(seed {results['options']['seed']}); total {results.get('seconds', 0):.0f} s."
        + (f" Command: `{command}`." if command else ""),
        "",
    ]
    for name, entry in results["models"].items():
        c = entry["config"]
        lines += [
            f"#### Model `{name}`: hidden {c['hidden']}, grid {c['grid'][0]}x{c['grid'][1]}, plan horizon "
            f"{c['plan_horizon']}, L {c['rollouts_train']} (train) / {c['rollouts_eval']} (eval), K {c['K']}, "
            f"{c['head']}, context layers {c['context_layers']}",
            "",
            "| what | variant | ms per call (median) | min | ms per scene | x Vanilla (median of rounds) | "
            "x Vanilla (ratio of medians) | load |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |",
        ]
        for bs, inf in entry["inference"].items():
            for v, row in inf["timing"].items():
                lines.append(
                    f"| inference, batch {bs} | {v} | {_f(row['median_ms'])} | {_f(row['min_ms'])} | "
                    f"{_f(row['per_scene_ms'], 2)} | {_f(row.get('ratio'), 2)} | "
                    f"{_f(row.get('ratio_of_medians'), 2)} | "
                    f"{inf['load_average'][0]:.1f}-{inf['load_average'][1]:.1f} |"
                )
        tr = entry["train"]
        for v, row in tr["timing"].items():
            lines.append(
                f"| train step, batch {tr['batch']} | {v} | {_f(row['median_ms'])} | {_f(row['min_ms'])} | "
                f"{_f(row['per_scene_ms'], 2)} | {_f(row.get('ratio'), 2)} | {_f(row.get('ratio_of_medians'), 2)} | "
                f"{tr['load_average'][0]:.1f}-{tr['load_average'][1]:.1f} |"
            )
        lines += ["", "Stage split (ms per call, from torch.profiler; `other` = glue outside the scopes):", ""]
        cols = [(f"infer b{bs} {v}", inf["stages"][v]) for bs, inf in entry["inference"].items() for v in inf["stages"]]
        cols += [(f"train b{tr['batch']} {v}", tr["stages"][v]) for v in tr["stages"]]
        lines.append("| stage | " + " | ".join(name for name, _ in cols) + " |")
        lines.append("| --- |" + " ---: |" * len(cols))
        for stage in STAGES:
            if any(stage in s["stages"] for _, s in cols):
                lines.append(f"| {stage} | " + " | ".join(_f(s["stages"].get(stage)) for _, s in cols) + " |")
        lines.append("| other | " + " | ".join(_f(s["other_ms"]) for _, s in cols) + " |")
        for phase in TRAIN_PHASES:
            if any(phase in s["phases"] for _, s in cols):
                lines.append(f"| (phase) {phase} | " + " | ".join(_f(s["phases"].get(phase)) for _, s in cols) + " |")
        lines.append("| **total (profiled)** | " + " | ".join(_f(s["total_ms"]) for _, s in cols) + " |")
        if any("device_stages" in s for _, s in cols):
            lines.append("| device total | " + " | ".join(_f(s.get("device_total_ms")) for _, s in cols) + " |")
            for stage in STAGES:
                if any(stage in s.get("device_stages", {}) for _, s in cols):
                    vals = " | ".join(_f(s.get("device_stages", {}).get(stage)) for _, s in cols)
                    lines.append(f"| device {stage} | {vals} |")
        if "memory" in entry:
            src = next(iter(entry["memory"].values())).get("peak_source", "")
            lines += ["", f"Peak memory, one fresh process per row, two calls after setup (MB; peak = {src}):", ""]
            cuda = any("cuda_peak_mb" in r for r in entry["memory"].values())
            head = "| variant / mode / batch | peak RSS | RSS before the calls | increase |"
            head += " CUDA peak allocated |" if cuda else ""
            lines += [head, "| --- | ---: | ---: | ---: |" + (" ---: |" if cuda else "")]
            for key, r in entry["memory"].items():
                if "error" in r:
                    lines.append(f"| {key} | error: {r['error']} | |")
                    continue
                row = f"| {key} | {r['peak_rss_mb']:.0f} | {r['rss_before_mb']:.0f} | {r['increase_mb']:.0f} |"
                lines.append(row + (f" {r.get('cuda_peak_mb', 0):.0f} |" if cuda else ""))
        if "shared_solve_ab" in entry:
            ab = entry["shared_solve_ab"]
            lines += [
                "",
                f"The shared IRL solve against the previous path (NLL by `maxent_irl_loss`, which solves the reward "
                f"again), interleaved, batch {ab['batch']} (load {ab['load_average']:.1f}):",
                "",
                "| what | path | ms per call (median) | min | x shared (median of rounds) |",
                "| --- | --- | ---: | ---: | ---: |",
            ]
            for what in ("inference", "train"):
                for path, row in ab[what].items():
                    lines.append(
                        f"| {what} | {path} | {_f(row['median_ms'])} | {_f(row['min_ms'])} | "
                        f"{_f(row.get('ratio'), 2)} |"
                    )
        if "sweeps" in entry:
            sb = results["options"]["sweep_batch"]
            lines += [
                "",
                f"Scaling, inference at batch {sb} (ms per scene, medians of interleaved rounds; agents / lane "
                "pieces: the real ones repeated to reach the count; L and the plan horizon only change FiM):",
                "",
                "| parameter | value | agents | lane pieces | FiM | Vanilla | FiM / Vanilla | load |",
                "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
            ]
            for r in entry["sweeps"]:
                lines.append(
                    f"| {r['parameter']} | {r['value']} | {r['agents']} | {r['lanes']} | "
                    f"{_f(r['fim_ms_per_scene'], 2)} "
                    f"| {_f(r['vanilla_ms_per_scene'], 2)} | {_f(r['ratio'], 2)} | {r['load_average']:.1f} |"
                )
        lines.append("")
    if "components" in results:
        lines += [
            "#### Components alone (median ms per call)",
            "",
            "| component | what | ms |",
            "| --- | --- | ---: |",
        ]
        lines += [f"| {r['component']} | {r['what']} | {r['ms']:.2f} |" for r in results["components"]]
        lines.append("")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--models", nargs="+", default=["shipped", "paper"], choices=list(MODELS))
    ap.add_argument("--quick", action="store_true", help="fewer rounds and sweep points, no paper model memory")
    ap.add_argument("--rounds", type=int, default=None)
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 32], help="inference batch sizes")
    ap.add_argument("--train-batch", type=int, default=32, help="training-step batch size")
    ap.add_argument("--sweep-batch", type=int, default=None, help="batch of the scaling sweeps (0: skip)")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-ab", action="store_true", help="skip the shared-solve before/after comparison")
    ap.add_argument(
        "--components",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also time fim_irl and the Mamba stack alone (default: on for cuda, off for cpu)",
    )
    ap.add_argument("--scenes", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="markdown file (raw figures in the .json next to it)")
    ap.add_argument("--child-memory", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_memory is not None:
        print(json.dumps(_child_memory(json.loads(args.child_memory))))
        return
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(
            f"--device {args.device}: this torch ({torch.__version__}) sees no CUDA device; install a CUDA build "
            "(e.g. `.venv/bin/pip install torch --index-url https://download.pytorch.org/whl/cu124`) or use "
            "--device cpu"
        )
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cuda = args.device.startswith("cuda")
    opts = StudyOptions(
        device=args.device,
        models=tuple(args.models),
        batch_sizes=tuple(args.batch_sizes),
        train_batch=args.train_batch,
        rounds=args.rounds or (3 if args.quick else 7),
        train_rounds=2 if args.quick else 3,
        sweep_batch=args.sweep_batch if args.sweep_batch is not None else (32 if cuda else 8),
        sweep_rounds=2 if args.quick else 3,
        memory=not args.no_memory,
        ab=not args.no_ab,
        components=cuda if args.components is None else args.components,
        quick=args.quick,
        num_scenes=args.scenes,
        seed=args.seed,
    )
    results = run_study(opts)
    text = to_markdown(results, command_line(__file__, argv))
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
        args.out.with_suffix(".json").write_text(json.dumps(results, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
