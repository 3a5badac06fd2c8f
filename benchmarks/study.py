"""The paper's ablation tables as a run ledger (issue 28): a fixed plan of bounded runs, each committed as it lands.

The plan (:data:`PLAN`) is written once, here: which tables, which rows (variants of
:data:`benchmarks.accuracy_highway.VARIANTS`), which corpus, which seeds, how many samples each run sees. Every run
is the converged recipe (``configs/highway_broad.yaml``) with its variant's overrides and a sample budget sized to
finish within 60 minutes on one core of the 2-core AMD EPYC (the recipe's 1x budget, 85k samples, took 43 min
there). A run is one ``(corpus, variant, seed)``: the full model's runs are shared by every table that has it.

    .venv/bin/python benchmarks/study.py --build                 # every corpus the plan needs, once (both cores)
    .venv/bin/python benchmarks/study.py --next --parallel 2     # the next two missing runs, committed as they land
    .venv/bin/python benchmarks/study.py --next --count 0        # ... until the plan is complete
    .venv/bin/python benchmarks/study.py --next --table table7   # only Table 7's runs (repeatable)
    .venv/bin/python benchmarks/study.py --status                # what has landed, what runs, what is missing
    .venv/bin/python benchmarks/study.py --tables                # the tables in RESULTS.md from what has landed
    .venv/bin/python benchmarks/study.py --backfill-curves       # validation curves into ledger files without them
    .venv/bin/python benchmarks/study.py --groups --table table4 # one table per scenario group (stdout), to read why

``--next`` takes the plan's runs in order (table by table, seed-major inside a table, so a table fills at 1, 2 and
then 3 seeds), first any run that was started and not finished (its ``last.pt`` is resumed), and skips the runs
another ``--next`` holds (a lock file with its pid; a dead holder's lock is taken over) and the runs whose corpus is
not completely built (its ``index.json`` says ``complete``), saying so once. Each finished run writes
``benchmarks/study/<corpus>/<variant>-seed<k>.json`` (write then rename): its test metrics per scenario group, its
best validation score, the seed, the commit, the machine, minutes, samples seen; with ``--commit`` (the default of
``--next``) that one file is committed at once, so a stop loses at most the runs in flight.

The test split is read only when a run is scored; ``--tables`` reads only the ledger. It writes each table (mean ±
sample std over the seeds that landed; a cell with fewer seeds says how many, a cell with none says missing) and
the paper's claims (:data:`CLAIMS`), each held, reversed or within the seed spread, between the markers
``<!-- study:begin -->`` and ``<!-- study:end -->`` of ``benchmarks/RESULTS.md`` (the section is appended once).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks._common import RESULTS, ROOT, git_state, machine_line, model_predictor, utc_stamp
from benchmarks.accuracy_highway import (
    BASELINES,
    SPLITS,
    TABLES,
    VARIANTS,
    Recipe,
    _write_json,
    build_split_horizons,
    evaluate_grouped,
    load_recipe,
    mean_std,
    split_dir,
    variant_horizon,
)

METRICS = ("brier-minFDE_6", "minFDE_6", "MR_6", "brier_6")
"""The columns of every table, the first the figure the claims read (GRT's claim reads ``brier_6``)."""

BEGIN, END = "<!-- study:begin -->", "<!-- study:end -->"


@dataclasses.dataclass(frozen=True)
class StudyTable:
    """One table of the paper: its rows are variants trained on one corpus."""

    key: str  # "table4"
    title: str
    corpus: str  # a key of Plan.corpora
    rows: tuple[tuple[str, str], ...]  # (row label, variant)


@dataclasses.dataclass(frozen=True)
class Claim:
    """An ordering the paper reports: ``order`` from best to worst by ``metric`` (lower is better)."""

    table: str
    text: str
    order: tuple[str, ...]  # variants, best first
    metric: str = "brier-minFDE_6"


@dataclasses.dataclass(frozen=True)
class Plan:
    """Everything the ledger runs. ``corpora`` maps a name to a corpus recipe YAML (``configs/bench_highway_*.yaml``).

    ``overrides`` are trainer ``--set`` overrides every run gets (before the variant's); ``budget`` is each run's
    ``train.time_budget`` (a sample count, so that every machine trains the same runs).
    """

    tables: tuple[StudyTable, ...]
    corpora: dict[str, Path]
    seeds: tuple[int, ...] = (0, 1, 2)
    config: Path = ROOT / "configs" / "highway_broad.yaml"
    budget: str = "85k samples"
    overrides: tuple[str, ...] = ()
    ledger: Path = ROOT / "benchmarks" / "study"
    runs: Path = ROOT / "runs" / "study"
    claims: tuple[Claim, ...] = ()  # the orderings --tables checks
    source: Path | None = None  # the plan file it was read from (None: PLAN)

    def __post_init__(self) -> None:
        for table in self.tables:
            if table.corpus not in self.corpora:
                raise ValueError(
                    f"study plan: table {table.key} reads corpus {table.corpus!r}, not in {sorted(self.corpora)}"
                )
            for _, variant in table.rows:
                if variant not in VARIANTS:
                    raise ValueError(f"study plan: table {table.key}: unknown variant {variant!r}")
        for claim in self.claims:
            table = next((t for t in self.tables if t.key == claim.table), None)
            if table is None or not set(claim.order) <= {v for _, v in table.rows}:
                raise ValueError(f"study plan: claim {claim.text!r} names rows its table {claim.table!r} lacks")


@dataclasses.dataclass(frozen=True, order=True)
class Job:
    """One run of the plan."""

    corpus: str
    variant: str
    seed: int

    @property
    def name(self) -> str:
        """``broad/vanilla-seed0``."""
        return f"{self.corpus}/{self.variant}-seed{self.seed}"


def _rows(name: str) -> tuple[tuple[str, str], ...]:
    return tuple(TABLES[name][1])


CLAIMS: tuple[Claim, ...] = (
    Claim("table4", "QIRL < C.A. < Vanilla", ("full", "cross_attention", "vanilla")),
    Claim("table5", "OGM and refinement together beat OGM alone", ("full", "ogm_only")),
    Claim("table5", "OGM and refinement together beat refinement alone", ("full", "refine_only")),
    Claim("table5", "OGM alone beats neither", ("ogm_only", "no_ogm_no_refine")),
    Claim("table5", "refinement alone beats neither", ("refine_only", "no_ogm_no_refine")),
    Claim("table6", "Bi-Mamba helps (MLP + Bi-Mamba beats MLP)", ("bimamba_no_sa", "mlp")),
    Claim("table6", "mode self-attention helps (MLP + SA beats MLP)", ("mlp_mode_sa", "mlp")),
    Claim("table6", "both together beat either", ("full", "bimamba_no_sa")),
    Claim("table7", "bi-directional beats uni-directional", ("full", "unimamba")),
    Claim("table8", "4 Mamba layers beat 2", ("depth4", "full")),
    Claim("table8", "4 Mamba layers beat 8", ("depth4", "depth8")),
    Claim("table2", "longer GRT supervision lowers Brier (L < M < S)", ("grt_l", "grt_m", "full"), "brier_6"),
)
"""The paper's orderings, each checked against the ledger by :func:`check_claim`."""


PLAN = Plan(
    tables=(
        StudyTable("table4", "Table 4: reasoning strategy", "broad", _rows("reasoning")),
        StudyTable("table5", "Table 5: occupancy head and refinement", "broad", _rows("ogm_refine")),
        StudyTable("table2", "Table 2: GRT supervision horizon (6 s future)", "6s", _rows("grt")),
        StudyTable("table6", "Table 6: decoder components", "broad", _rows("decoder")),
        StudyTable("table7", "Table 7: Mamba direction", "broad", _rows("direction")),
        StudyTable("table8", "Table 8: Mamba depth", "broad", _rows("depth")),
    ),
    corpora={
        "broad": ROOT / "configs" / "bench_highway_broad.yaml",
        "6s": ROOT / "configs" / "bench_highway_grt.yaml",  # 12 s of future kept: GRT-S, M and L
    },
    claims=CLAIMS,
)
"""The plan: Tables 4 and 5 first (the issue's targets), then 2, 6, 7, 8; three seeds each."""


def load_plan(path: str | os.PathLike[str]) -> Plan:
    """A plan of one's own from a YAML file (relative paths are read from the repository root)::

        tables:
          - {key: t4, title: Reasoning, corpus: tiny, rows: [[Vanilla, vanilla], [QIRL, full]]}
        corpora: {tiny: configs/my_corpus.yaml}
        seeds: [0, 1]
        budget: 64 samples
        overrides: [train.eval_every=2]   # optional, like config, ledger and runs

    Raises:
        ValueError: Naming the file and the key that is missing or wrong.
    """
    import yaml

    file = Path(path)
    try:
        data = yaml.safe_load(file.read_text())
        if not isinstance(data, dict):
            raise TypeError("expected a mapping at the top")
        tables = tuple(
            StudyTable(
                str(t["key"]),
                str(t.get("title", t["key"])),
                str(t["corpus"]),
                tuple((str(label), str(variant)) for label, variant in t["rows"]),
            )  # fmt: skip
            for t in data["tables"]
        )
        root = lambda value: ROOT / value  # noqa: E731 - a path relative to the repository root (absolute stays)
        kwargs: dict[str, Any] = {"tables": tables, "corpora": {str(k): root(v) for k, v in data["corpora"].items()}}
        for key in ("config", "ledger", "runs"):
            if key in data:
                kwargs[key] = root(data[key])
        if "seeds" in data:
            kwargs["seeds"] = tuple(int(s) for s in data["seeds"])
        if "budget" in data:
            kwargs["budget"] = str(data["budget"])
        if "overrides" in data:
            kwargs["overrides"] = tuple(str(o) for o in data["overrides"])
        kwargs["claims"] = tuple(
            Claim(
                str(c["table"]),
                str(c.get("text", c["table"])),
                tuple(str(v) for v in c["order"]),
                str(c.get("metric", "brier-minFDE_6")),
            )  # fmt: skip
            for c in data.get("claims") or []
        )
        return Plan(**kwargs, source=file.resolve())
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as error:
        what = f"missing key {error}" if isinstance(error, KeyError) else str(error)
        raise ValueError(f"study plan {file}: {what}") from error


# ------------------------------------------------------------------------------------------------ the ledger
def jobs(plan: Plan) -> list[Job]:
    """Every run of the plan once, in plan order: table by table, seed-major inside a table."""
    seen: dict[Job, None] = {}
    for table in plan.tables:
        for seed in plan.seeds:
            for _, variant in table.rows:
                seen.setdefault(Job(table.corpus, variant, seed), None)
    return list(seen)


def result_path(plan: Plan, job: Job) -> Path:
    """The ledger file of a run."""
    return plan.ledger / job.corpus / f"{job.variant}-seed{job.seed}.json"


def run_dir(plan: Plan, job: Job) -> Path:
    """The training folder of a run (checkpoints, logs; not committed)."""
    return plan.runs / job.corpus / job.variant / f"seed{job.seed}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock_path(plan: Plan, job: Job) -> Path:
    return run_dir(plan, job) / "LOCK"


def held(plan: Plan, job: Job) -> bool:
    """Whether a live process holds the run."""
    lock = _lock_path(plan, job)
    try:
        pid = int(lock.read_text().strip() or 0)
    except (OSError, ValueError):
        return False
    return pid > 0 and _alive(pid)


def acquire(plan: Plan, job: Job, pid: int | None = None) -> bool:
    """Take the run's lock for ``pid`` (default: this process); False if a live process holds it."""
    lock = _lock_path(plan, job)
    lock.parent.mkdir(parents=True, exist_ok=True)
    pid = os.getpid() if pid is None else pid
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if held(plan, job):
                return False
            lock.unlink(missing_ok=True)  # a dead holder's lock
            continue
        with os.fdopen(fd, "w") as handle:
            handle.write(str(pid))
        return True
    return False


def release(plan: Plan, job: Job) -> None:
    """Drop the run's lock."""
    _lock_path(plan, job).unlink(missing_ok=True)


def status(plan: Plan) -> dict[str, list[Job]]:
    """``{"landed", "running", "started", "missing"}``: each run of the plan in one of them, in plan order."""
    out: dict[str, list[Job]] = {"landed": [], "running": [], "started": [], "missing": []}
    for job in jobs(plan):
        if result_path(plan, job).is_file():
            out["landed"].append(job)
        elif held(plan, job):
            out["running"].append(job)
        elif (run_dir(plan, job) / "last.pt").is_file():
            out["started"].append(job)
        else:
            out["missing"].append(job)
    return out


def next_jobs(plan: Plan, count: int, tables: Sequence[str] = ()) -> list[Job]:
    """The next ``count`` runs to do: unfinished ones first (resumed), then missing ones in plan order.

    ``tables``: only the runs of these tables (keys such as ``"table7"``); empty: every table's.
    """
    state = status(plan)
    wanted = set(table_jobs(plan, tables))
    return [j for j in state["started"] + state["missing"] if j in wanted][:count]


def table_jobs(plan: Plan, tables: Sequence[str] = ()) -> list[Job]:
    """The runs of the named tables, in plan order (every run of the plan when ``tables`` is empty).

    Raises:
        ValueError: A key that is not a table of the plan.
    """
    keys = {t.key for t in plan.tables}
    unknown = [k for k in tables if k not in keys]
    if unknown:
        raise ValueError(f"study plan: no table {unknown[0]!r}; its tables are {sorted(keys)}")
    if not tables:
        return jobs(plan)
    chosen = [t for t in plan.tables if t.key in tables]
    return [j for j in jobs(plan) if any(j.corpus == t.corpus and j.variant in {v for _, v in t.rows} for t in chosen)]


def unbuilt(plan: Plan, job: Job) -> str | None:
    """Why a run cannot start yet (a split it reads is not completely built), or None when it can.

    A run on a half-built corpus would train on the shards that happen to be there, so ``--next`` leaves it.
    """
    recipe = _recipe(plan, job.corpus)
    for split in SPLITS:
        folder = split_dir(recipe, split, variant_horizon(job.variant))
        try:
            complete = json.loads((folder / "index.json").read_text()).get("complete", False)
        except (OSError, ValueError):
            complete = False
        if not complete:
            return f"{os.path.relpath(folder, ROOT)} is not completely built (run study.py --build)"
    return None


# ------------------------------------------------------------------------------------------------ one run
def _recipe(plan: Plan, corpus: str) -> Recipe:
    return load_recipe(plan.corpora[corpus])


def train_config(plan: Plan, job: Job) -> dict[str, Any]:
    """The trainer config of a run: the plan's config, its overrides, the corpus, the budget, the variant."""
    from fim_predictor.training.config import load_config

    recipe = _recipe(plan, job.corpus)
    horizon = variant_horizon(job.variant)
    sets = {
        "data.source": "shards",
        "data.train": str(split_dir(recipe, "train", horizon)),
        "data.val": str(split_dir(recipe, "val", horizon)),
        "model.future_steps": recipe.future_steps,
        "train.time_budget": plan.budget,
        "train.max_steps": None,
        "train.seed": job.seed,
        "train.threads": 1,
        "log.progress": False,
        "out": str(run_dir(plan, job)),
    }
    overrides = [f"{k}={json.dumps(v)}" for k, v in sets.items()] + list(plan.overrides)
    overrides += [f"{k}={json.dumps(v)}" for k, v in VARIANTS[job.variant].items()]
    return load_config(plan.config, overrides)


def val_curve(folder: Path, batch_size: int, metric: str = METRICS[0]) -> list[list[float]]:
    """``[[samples seen, metric], ...]`` of every validation of a run (its ``val_log.csv``); [] without one.

    A resumed run may have validated a step twice (once before a stop, once after); the last line of a step wins.
    """
    import csv

    path = folder / "val_log.csv"
    if not path.is_file():
        return []
    by_step: dict[int, float] = {}
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            if row.get(metric) not in (None, ""):
                by_step[int(row["step"])] = float(row[metric])
    return [[step * batch_size, value] for step, value in sorted(by_step.items())]


def backfill_curves(plan: Plan) -> list[Job]:
    """Add ``val_curve`` to landed records written before it existed, from their run folders; returns those jobs."""
    done = []
    for job, record in landed(plan).items():
        if record.get("val_curve"):
            continue
        config = train_config(plan, job)
        curve = val_curve(run_dir(plan, job), int(config["train"]["batch_size"]))
        if curve:
            _write_json(result_path(plan, job), record | {"val_curve": curve})
            done.append(job)
    return done


def run_job(plan: Plan, job: Job, *, test_limit: int | None = None) -> dict[str, Any]:
    """Train one run (resuming its ``last.pt``), score its ``best.pt`` on the test split, write its ledger file.

    Returns:
        The record written to :func:`result_path`.
    """
    import torch

    from fim_predictor.data.dataset import ShardDataset
    from fim_predictor.inference import load_predictor
    from fim_predictor.training.trainer import train

    torch.set_num_threads(1)
    code = _commit()  # the code this process runs, read before the ledger moves HEAD while it trains
    config = train_config(plan, job)
    start = time.perf_counter()
    result = train(config, resume="auto")
    train_minutes = (time.perf_counter() - start) / 60.0
    start = time.perf_counter()
    test = ShardDataset(split_dir(_recipe(plan, job.corpus), "test"))
    model, _ = load_predictor(run_dir(plan, job) / "best.pt", "cpu")
    metrics = evaluate_grouped({"model": model_predictor(model)}, test, limit=test_limit)["model"]
    from fim_predictor.checkpoint import load_checkpoint

    # the run's training time over all its sessions (a resumed run's summary.json holds its last session's only)
    elapsed = (load_checkpoint(run_dir(plan, job) / "last.pt", map_location="cpu").data_state or {}).get("elapsed")
    record = {
        "corpus": job.corpus,
        "variant": job.variant,
        "seed": job.seed,
        "overrides": VARIANTS[job.variant],
        "plan_overrides": list(plan.overrides),
        "budget": plan.budget,
        "samples_seen": int(result.step) * int(config["train"]["batch_size"]),
        "steps": int(result.step),
        "val_best": result.best,
        "val_curve": val_curve(run_dir(plan, job), int(config["train"]["batch_size"])),
        "train_minutes_this_session": train_minutes,
        "train_minutes": float(elapsed) / 60.0 if elapsed else train_minutes,
        "test_minutes": (time.perf_counter() - start) / 60.0,
        "test_samples": int(metrics["all"]["count"]),
        "test_digest": test.content_digest(),  # of the whole split, which build of it was read
        **code,
        "machine": machine_line(),
        "date": utc_stamp(),
        "test": metrics,
    }
    _write_json(result_path(plan, job), record)
    return record


def _commit() -> dict[str, Any]:
    """``commit`` (HEAD's short hash, ``None`` without git) and ``dirty`` (tracked files changed) for a record.

    Read when a run starts: other runs land and commit while it trains, and a record names the code that made it.
    """
    state = git_state()
    return {"commit": state["git_commit"] or None, "dirty": state["git_dirty"]}


def commit_result(paths: Sequence[Path], job: Job) -> bool:
    """Commit these ledger files, and only them (``git commit --only``); False (with a message) if git refuses."""
    rel = [os.path.relpath(p, ROOT) for p in paths if p.is_file()]
    add = subprocess.run(["git", "add", "--", *rel], cwd=ROOT, capture_output=True, text=True)
    done = add.returncode == 0 and (
        subprocess.run(
            ["git", "commit", "--only", "-m", f"study: {job.name} landed", "--", *rel],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).returncode
        == 0
    )
    if not done:
        print(f"study: {rel} written but not committed (commit it by hand)", file=sys.stderr)
    return done


def baselines(plan: Plan, corpus: str) -> dict[str, Any]:
    """Constant velocity and lane-CV-6 on a corpus's test split (computed once, kept in the ledger)."""
    path = plan.ledger / corpus / "baselines.json"
    if path.is_file():
        return json.loads(path.read_text())
    from fim_predictor.data.dataset import ShardDataset

    test = ShardDataset(split_dir(_recipe(plan, corpus), "test"))
    data = {"date": utc_stamp(), "machine": machine_line(), "metrics": evaluate_grouped(BASELINES, test)}
    _write_json(path, data)
    return data


# ------------------------------------------------------------------------------------------------ tables
def landed(plan: Plan) -> dict[Job, dict[str, Any]]:
    """Every ledger record of the plan that has landed."""
    out = {}
    for job in jobs(plan):
        path = result_path(plan, job)
        if path.is_file():
            out[job] = json.loads(path.read_text())
    return out


def cell(records: Sequence[dict[str, Any]], metric: str, group: str = "all") -> tuple[float, float, int]:
    """Mean, sample std and count of ``metric`` over the records (seeds) of one row."""
    return mean_std(r["test"].get(group, {}).get(metric, math.nan) for r in records)


def _row_records(plan: Plan, records: dict[Job, dict[str, Any]], corpus: str, variant: str) -> list[dict[str, Any]]:
    return [records[j] for j in (Job(corpus, variant, s) for s in plan.seeds) if j in records]


def check_claim(plan: Plan, claim: Claim, records: dict[Job, dict[str, Any]]) -> tuple[str, str]:
    """``(verdict, numbers)``: ``held`` (every step of the order beyond the seeds' spread), ``reversed`` (some step
    the other way beyond it), ``within the seed spread``, or ``not enough seeds`` (a row with fewer than 2)."""
    corpus = next(t.corpus for t in plan.tables if t.key == claim.table)
    cells = [cell(_row_records(plan, records, corpus, v), claim.metric) for v in claim.order]
    numbers = " < ".join(
        f"{v} {m:.3f} ± {s:.3f} ({n})" if n else f"{v} missing" for v, (m, s, n) in zip(claim.order, cells, strict=True)
    )
    if any(n < 2 for _, _, n in cells):
        return "not enough seeds", numbers
    verdicts = []
    for (m1, s1, _), (m2, s2, _) in zip(cells, cells[1:], strict=False):
        spread = math.hypot(s1, s2)
        verdicts.append("held" if m2 - m1 > spread else "reversed" if m1 - m2 > spread else "within")
    if "reversed" in verdicts:
        return "reversed", numbers
    return ("held" if all(v == "held" for v in verdicts) else "within the seed spread"), numbers


def _fmt(stats: tuple[float, float, int], seeds: int, *, short: bool = False) -> str:
    """A cell: mean ± std, the seed count where fewer than ``seeds``; ``short``: ``-`` and ``(n)`` (group tables)."""
    mean, std, n = stats
    if n == 0:
        return "-" if short else "missing"
    text = f"{mean:.3f} ± {std:.3f}" if n > 1 else f"{mean:.3f}"
    if n == seeds:
        return text
    return f"{text} ({n})" if short else f"{text} ({n} of {seeds} seeds)"


def scored_builds(records: Sequence[dict[str, Any]]) -> dict[tuple[int, str | None], list[dict[str, Any]]]:
    """The records grouped by the build of the test split they were scored on: ``(samples, content digest)``.

    The digest (:meth:`ShardDataset.content_digest`) is ``None`` in records written before it was kept.
    """
    out: dict[tuple[int, str | None], list[dict[str, Any]]] = {}
    for r in records:
        samples = int(r.get("test_samples") or r["test"]["all"]["count"])
        out.setdefault((samples, r.get("test_digest")), []).append(r)
    return out


def _builds_note(plan: Plan, records: dict[Job, dict[str, Any]], table: StudyTable) -> list[str]:
    """A line under a table whose runs read more than one build of its test split (a corpus rebuilt elsewhere)."""
    rows = [r for _, v in table.rows for r in _row_records(plan, records, table.corpus, v)]
    builds = scored_builds(rows)
    if len(builds) < 2:
        return []
    parts = []
    for (samples, digest), group in builds.items():
        runs = ", ".join(f"{r['variant']} s{r['seed']}" for r in group)
        parts.append(f"{samples:,} samples ({f'digest {digest[:12]}' if digest else 'digest not recorded'}): {runs}")
    return [f"Runs scored on {len(builds)} builds of this test split: " + "; ".join(parts) + ".", ""]


def tables_markdown(
    plan: Plan, records: dict[Job, dict[str, Any]], base: dict[str, dict[str, Any]] | None = None
) -> str:
    """The ledger's tables and claims as markdown (no test split is read)."""
    state = {job: "landed" for job in records}
    total = len(jobs(plan))
    lines = [
        "## The paper's ablation tables from the run ledger (benchmarks/study.py, issue 28)",
        "",
        f"Plan: {total} runs ({len(plan.tables)} tables x {len(plan.seeds)} seeds; the full model's runs shared), "
        f"each `{os.path.relpath(plan.config, ROOT)}` with its variant's overrides and a budget of {plan.budget}"
        + (f", plus `{' '.join(plan.overrides)}`" if plan.overrides else "")
        + f". Landed: {len(state)} of {total}. Each cell: mean ± sample std over the seeds that landed, on the "
        "corpus's whole test split. Regenerate: `.venv/bin/python benchmarks/study.py --tables`.",
        "",
    ]
    for table in plan.tables:
        lines += [f"### {table.title} (corpus `{table.corpus}`)", ""]
        lines += ["| row | " + " | ".join(METRICS) + " | minutes | samples |", "|---|" + "---:|" * (len(METRICS) + 2)]
        for label, variant in table.rows:
            rows = _row_records(plan, records, table.corpus, variant)
            cells = " | ".join(_fmt(cell(rows, m), len(plan.seeds)) for m in METRICS)
            minutes = f"{sum(r['train_minutes'] for r in rows) / len(rows):.0f}" if rows else "-"
            samples = f"{rows[0]['samples_seen']:,}" if rows else "-"
            lines.append(f"| {label} (`{variant}`) | {cells} | {minutes} | {samples} |")
        if base and table.corpus in base:
            for name, groups in base[table.corpus]["metrics"].items():
                m = groups["all"]
                lines.append(f"| {name} | " + " | ".join(f"{m[k]:.3f}" for k in METRICS) + " | - | - |")
        lines.append("")
        lines += _builds_note(plan, records, table)
    lines += curves_markdown(plan, records)
    lines += [
        "### The paper's claims",
        "",
        "| table | claim | verdict | numbers (mean ± std (seeds)) |",
        "|---|---|---|---|",
    ]
    for claim in plan.claims:
        verdict, numbers = check_claim(plan, claim, records)
        lines.append(f"| {claim.table} | {claim.text} | {verdict} | {claim.metric}: {numbers} |")
    return "\n".join(lines) + "\n"


def groups_markdown(plan: Plan, records: dict[Job, dict[str, Any]], table: StudyTable, metric: str) -> str:
    """``metric`` of every row of ``table`` in every scenario group its records were scored on (no test split is read).

    One line a group (``all`` first, then the groups in the order the records hold them), one column a row: mean ±
    sample std over the row's landed seeds, their count in brackets where fewer than the plan's; ``-`` where none
    has the group. The test samples of the group are the last column (from the first record that has it).
    """
    rows = [(label, variant, _row_records(plan, records, table.corpus, variant)) for label, variant in table.rows]
    groups: dict[str, int] = {}
    for _, _, recs in rows:
        for r in recs:
            for group, metrics in r["test"].items():
                groups.setdefault(group, int(metrics.get("count", 0)))
    lines = [
        f"{table.title} (corpus `{table.corpus}`), test {metric} by scenario group:",
        "",
        "| group | " + " | ".join(f"{label} (`{variant}`)" for label, variant, _ in rows) + " | samples |",
        "|---|" + "---:|" * (len(rows) + 1),
    ]
    for group, count in groups.items():
        values = [
            _fmt(cell([r for r in recs if group in r["test"]], metric, group), len(plan.seeds), short=True)
            for _, _, recs in rows
        ]
        lines.append(f"| {group} | " + " | ".join(values) + f" | {count:,} |")
    return "\n".join(lines) + "\n"


def curves_markdown(plan: Plan, records: dict[Job, dict[str, Any]]) -> list[str]:
    """Each row's validation curve (mean over its landed seeds at each validation), to read a claim against: a row
    still falling steeply at the end of the budget is limited by the budget, one flat for its last third is not."""
    lines: list[str] = []
    for table in plan.tables:
        rows = []
        for label, variant in table.rows:
            curves = [r["val_curve"] for r in _row_records(plan, records, table.corpus, variant) if r.get("val_curve")]
            if curves:
                rows.append((label, variant, curves))
        if not rows:
            continue
        samples = sorted({int(k) for _, _, curves in rows for c in curves for k, _ in c})
        if not lines:
            lines += [
                "### Validation during training",
                "",
                f"Validation {METRICS[0]} (the corpus's val split, EMA weights) at each validation, mean over the "
                "row's landed seeds (their count in brackets); a row still falling steeply at the end is limited "
                "by the budget.",
                "",
            ]
        head = " | ".join(f"{k / 1000:.0f}k" if k >= 1000 else str(k) for k in samples)  # samples seen
        lines += [f"{table.title}:", "", f"| row | {head} |", "|---|" + "---:|" * len(samples)]
        for label, variant, curves in rows:
            values = []
            for k in samples:
                at = [v for c in curves for kk, v in c if int(kk) == k]
                if not at:
                    values.append("-")
                    continue
                seeds = f" ({len(at)})" if len(at) != len(curves) else ""  # fewer seeds validated here
                values.append(f"{sum(at) / len(at):.3f}{seeds}")
            lines.append(f"| {label} (`{variant}`), {len(curves)} seed(s) | " + " | ".join(values) + " |")
        lines.append("")
    return lines


def write_tables(plan: Plan, path: Path = RESULTS) -> str:
    """Put :func:`tables_markdown` between the study markers of ``path`` (appended once); returns the markdown."""
    records = landed(plan)
    base = {}
    for corpus in sorted({t.corpus for t in plan.tables}):
        file = plan.ledger / corpus / "baselines.json"
        if file.is_file():
            base[corpus] = json.loads(file.read_text())
    text = tables_markdown(plan, records, base)
    block = f"{BEGIN}\n{text}{END}\n"
    old = path.read_text() if path.is_file() else ""
    if BEGIN in old and END in old:
        head, rest = old.split(BEGIN, 1)
        new = head + block + rest.split(END, 1)[1].lstrip("\n")
    else:
        new = old.rstrip("\n") + "\n\n" + block if old else block
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(new)
    os.replace(tmp, path)
    return text


# ------------------------------------------------------------------------------------------------ commands
def build(plan: Plan, workers: int) -> None:
    """Build every split every table needs; resumable. GRT-M / L train and val come in GRT-S's pass."""
    needed: dict[str, set[str]] = {}
    for table in plan.tables:
        needed.setdefault(table.corpus, {"S"}).update(variant_horizon(v) for _, v in table.rows)
    for corpus, horizons in needed.items():
        recipe = _recipe(plan, corpus)
        for split in SPLITS:  # every horizon of a split from one simulation of its scenes
            wanted = ["S"] if split == "test" else sorted(horizons, key="SML".index)
            summaries = build_split_horizons(recipe, split, wanted, workers=workers, progress=True)
            for horizon, summary in summaries.items():
                print(f"{corpus} {split} (GRT-{horizon}): {summary['samples']} samples", flush=True)


def run_next(
    plan: Plan,
    *,
    count: int,
    parallel: int,
    commit: bool,
    tables: Sequence[str] = (),
    test_limit: int | None = None,
) -> list[Job]:
    """Run up to ``count`` next runs (0: until none is left), ``parallel`` at once, each in its own process.

    ``tables`` limits them to those tables' runs; a run whose corpus is not completely built is left (said once).
    """
    done: list[Job] = []
    running: list[tuple[subprocess.Popen, Job]] = []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    started = 0
    told: set[Job] = set()
    while True:
        while len(running) < max(1, parallel) and (count == 0 or started < count):
            taken = {j for _, j in running}
            candidates = []
            for j in next_jobs(plan, len(jobs(plan)), tables):
                if j in taken:
                    continue
                why = unbuilt(plan, j)
                if why is None:
                    candidates.append(j)
                elif j not in told:
                    print(f"study: leaving {j.name}: {why}", flush=True)
                    told.add(j)
            job = next((j for j in candidates if acquire(plan, j)), None)
            if job is None:
                break
            log = run_dir(plan, job) / "stdout.log"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--one", job.corpus, job.variant, str(job.seed)]
            if plan.source is not None:
                cmd += ["--plan", str(plan.source)]
            if test_limit:
                cmd += ["--test-limit", str(test_limit)]
            with open(log, "a") as handle:
                proc = subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
            _lock_path(plan, job).write_text(str(proc.pid))  # the child holds it while it lives
            print(f"study: started {job.name} (pid {proc.pid}) -> {log}", flush=True)
            running.append((proc, job))
            started += 1
        if not running:
            return done
        time.sleep(1.0)
        for proc, job in list(running):
            if proc.poll() is None:
                continue
            running.remove((proc, job))
            release(plan, job)
            path = result_path(plan, job)
            if proc.returncode == 0 and path.is_file():
                done.append(job)
                print(f"study: {job.name} landed -> {os.path.relpath(path, ROOT)}", flush=True)
                if commit:
                    commit_result([path, plan.ledger / job.corpus / "baselines.json"], job)
            else:
                print(f"study: {job.name} FAILED (exit {proc.returncode}; see its stdout.log)", flush=True)


def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--build", action="store_true", help="build every corpus split the plan needs")
    what.add_argument("--next", action="store_true", help="run the next missing runs of the plan")
    what.add_argument("--status", action="store_true", help="what has landed, runs, was started, is missing")
    what.add_argument("--tables", action="store_true", help="write the tables into benchmarks/RESULTS.md")
    what.add_argument(
        "--backfill-curves", action="store_true", help="add validation curves to ledger files written without them"
    )
    what.add_argument(
        "--groups", action="store_true", help="print each table by scenario group (with --table: those tables)"
    )
    what.add_argument("--one", nargs=3, metavar=("CORPUS", "VARIANT", "SEED"), help=argparse.SUPPRESS)
    p.add_argument("--plan", help="a plan YAML of one's own (see load_plan); default: the paper's, PLAN")
    p.add_argument(
        "--table", action="append", default=[], metavar="KEY",
        help="--next / --status / --groups: only this table's runs (repeatable; e.g. table7)",
    )  # fmt: skip
    p.add_argument("--count", type=int, default=1, help="--next: how many runs (0: until the plan is complete)")
    p.add_argument("--parallel", type=int, default=1, help="--next: runs at once (one core each)")
    p.add_argument("--metric", default=METRICS[0], choices=METRICS, help="--groups: the figure (default %(default)s)")
    p.add_argument("--no-commit", action="store_true", help="--next: leave the ledger files uncommitted")
    p.add_argument("--workers", type=int, default=2, help="--build: builder processes")
    p.add_argument("--test-limit", type=int, help=argparse.SUPPRESS)  # smoke runs: score this many test samples
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status (2 for bad arguments)."""
    args = make_parser().parse_args(argv)
    try:
        plan = load_plan(args.plan) if args.plan else PLAN
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.count < 0 or args.parallel < 1 or args.workers < 1:
        print("error: --count must be >= 0, --parallel and --workers >= 1", file=sys.stderr)
        return 2
    try:
        table_jobs(plan, args.table)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.build:
        build(plan, args.workers)
    elif args.one:
        corpus, variant, seed = args.one
        job = Job(corpus, variant, int(seed))
        if job not in jobs(plan):
            print(f"error: {job.name} is not a run of the plan", file=sys.stderr)
            return 2
        record = run_job(plan, job, test_limit=args.test_limit)
        baselines(plan, corpus)
        print(json.dumps({k: v for k, v in record.items() if k != "test"} | {"all": record["test"]["all"]}, indent=1))
    elif args.next:
        finished = run_next(plan, count=args.count, parallel=args.parallel, commit=not args.no_commit,
                            tables=args.table, test_limit=args.test_limit)  # fmt: skip
        print(f"study: {len(finished)} run(s) landed; {len(status(plan)['missing'])} missing")
    elif args.backfill_curves:
        for job in backfill_curves(plan):
            print(f"study: added the validation curve to {result_path(plan, job)}")
    elif args.status:
        wanted = set(table_jobs(plan, args.table))
        for state, items in status(plan).items():
            items = [j for j in items if j in wanted]
            print(f"{state} ({len(items)}): " + (", ".join(j.name for j in items) or "-"))
    elif args.groups:
        records = landed(plan)
        chosen = [t for t in plan.tables if not args.table or t.key in args.table]
        print("\n".join(groups_markdown(plan, records, t, args.metric) for t in chosen), end="")
    else:
        print(write_tables(plan), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
