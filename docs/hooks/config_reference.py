"""MkDocs hook: the configuration reference, generated from the config code at build time.

A page holding the marker ``<!-- config-reference -->`` gets it replaced by tables of every setting: the training
config file (:data:`fim_predictor.training.config.DEFAULTS`, its ranges, choices and the comment beside each key),
its ``model`` section (:class:`fim_predictor.model.config.FiMConfig` and its sub-configs), ``data.sample``
(:class:`fim_env.sample.SampleConfig`) and the highway-env generator (:class:`fim_env.scenes.HighwayConfig`). For each
key: its type, the values the code accepts (where it checks them), its default and its documentation (the dataclass
docstring's ``Attributes`` entry, or the comment in ``DEFAULTS``).

Nothing here is written by hand per key: a key added to the code appears in the reference at the next build, and
``tests/test_docs.py`` fails when a key has no description. Run as a script it prints the generated Markdown.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import re
import textwrap
import tokenize
import types
import typing
from typing import Any

import yaml

MARKER = "<!-- config-reference -->"
PRESET_NAMES = ("highway", "av2", "nuscenes")
"""Presets whose model values are shown beside the default (``model.preset``)."""


class Row(typing.NamedTuple):
    """One setting of the reference."""

    key: str
    type: str
    allowed: str
    default: str
    description: str


# ---------------------------------------------------------------------------------------------------- helpers


def _cell(text: str) -> str:
    """Table-cell text: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _value(value: Any) -> str:
    """A default as inline code (YAML spelling: ``null``, ``true``, ``[a, b]``)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return type(v).__name__ + "(...)"
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, typing.Mapping):
            return {str(k): plain(x) for k, x in v.items()}
        return v

    text = yaml.safe_dump(plain(value), default_flow_style=True, width=10_000).strip()
    text = text.removesuffix("\n...").removesuffix("...").strip()
    return f"`{text}`"


def _type_name(hint: Any) -> str:
    """A type hint as text, with ``Literal`` choices spelled out."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _type_name(a) for a in args)
    if origin is not None:
        name = getattr(origin, "__name__", str(origin))
        return f"{name}[{', '.join(_type_name(a) for a in args)}]" if args else name
    if hint is type(None):
        return "null"
    return getattr(hint, "__name__", str(hint))


def attribute_docs(cls: type) -> dict[str, str]:
    """``{field: text}`` of the ``Attributes:`` section of a class docstring and of its bases' (own first).

    An entry may name several fields (``encoder, grid, qirl: Component configs``).
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        text = inspect.cleandoc(klass.__dict__.get("__doc__") or "")
        docs.update(_parse_attributes(text))
    return docs


def _parse_attributes(doc: str) -> dict[str, str]:
    lines = doc.splitlines()
    out: dict[str, str] = {}
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return out
    names: list[str] = []
    indent: int | None = None
    for line in lines[start + 1 :]:
        if not line.strip():
            continue
        level = len(line) - len(line.lstrip())
        if level == 0:
            break
        if indent is None:
            indent = level
        match = re.match(r"\s*([\w, ]+?)(?:\s*\([^)]*\))?:\s(.*)", line) if level == indent else None
        if match:
            names = [n.strip() for n in match.group(1).split(",")]
            for name in names:
                out[name] = match.group(2).strip()
        elif names:
            for name in names:
                out[name] += " " + line.strip()
    return out


def _message(node: ast.expr, subst: dict[str, str]) -> str:
    """The text of a ``raise ValueError(...)`` message, without its ``got ...`` tail."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        text = node.value
    elif isinstance(node, ast.JoinedStr):
        parts = []
        for value in node.values:
            if isinstance(value, ast.Constant):
                parts.append(str(value.value))
            elif isinstance(value, ast.FormattedValue) and isinstance(value.value, ast.Name):
                parts.append(subst.get(value.value.id, "…"))
            else:
                parts.append("…")
        text = "".join(parts)
    else:
        return ""
    text = re.split(r",? got |; got |\(got ", text)[0]
    return text.strip().rstrip(",;:")


def _self_attrs(node: ast.AST) -> set[str]:
    """Dotted names read from ``self`` inside ``node`` (``self.decoder.token_stride`` -> ``decoder.token_stride``)."""
    found: set[str] = set()
    for sub in ast.walk(node):
        if isinstance(sub, ast.Attribute):
            chain, cur = [], sub
            while isinstance(cur, ast.Attribute):
                chain.append(cur.attr)
                cur = cur.value
            if isinstance(cur, ast.Name) and cur.id == "self":
                found.add(".".join(reversed(chain)))
    return found


def dataclass_checks(cls: type) -> dict[str, list[str]]:
    """``{field path: [check messages]}`` read from the ``__post_init__`` / ``validate`` of ``cls`` and its bases.

    A ``raise ValueError(message)`` under an ``if`` is attached to every ``self`` attribute the condition reads (a
    loop over a dict literal of ``"name": self.name`` entries attaches it to each entry, ``{name}`` filled in).
    """
    checks: dict[str, list[str]] = {}
    for klass in cls.__mro__:
        for method in ("__post_init__", "validate"):
            fn = klass.__dict__.get(method)
            if fn is None:
                continue
            tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
            _collect_checks(tree, checks)
    return checks


def _collect_checks(tree: ast.AST, checks: dict[str, list[str]]) -> None:
    dict_literals: dict[str, dict[str, str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict) and len(node.targets) == 1:
            target = node.targets[0]
            if isinstance(target, ast.Name):
                entries = {}
                for k, v in zip(node.value.keys, node.value.values, strict=True):
                    attrs = _self_attrs(v) if v is not None else set()
                    if isinstance(k, ast.Constant) and len(attrs) == 1:
                        entries[str(k.value)] = attrs.pop()
                dict_literals[target.id] = entries

    def visit(node: ast.AST, loop: tuple[str, dict[str, str]] | None) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.For) and isinstance(child.target, ast.Tuple):
                source = child.iter
                if (
                    isinstance(source, ast.Call)
                    and isinstance(source.func, ast.Attribute)
                    and isinstance(source.func.value, ast.Name)
                    and source.func.value.id in dict_literals
                    and isinstance(child.target.elts[0], ast.Name)
                ):
                    visit(child, (child.target.elts[0].id, dict_literals[source.func.value.id]))
                    continue
            if isinstance(child, ast.If):
                for raise_ in (n for n in child.body if isinstance(n, ast.Raise)):
                    exc = raise_.exc
                    if not (isinstance(exc, ast.Call) and exc.args):
                        continue
                    names = _self_attrs(child.test)
                    if names:
                        text = _message(exc.args[0], {})
                        for name in names:
                            checks.setdefault(name, []).append(text)
                    elif loop is not None:
                        var, entries = loop
                        for key, attr in entries.items():
                            checks.setdefault(attr, []).append(_message(exc.args[0], {var: key}))
            visit(child, loop)

    visit(tree, None)


def _allowed_from_checks(hint: Any, messages: list[str]) -> str:
    parts = []
    if typing.get_origin(hint) is typing.Literal:
        parts.append("one of " + ", ".join(f"`{a}`" for a in typing.get_args(hint)))
    literal = typing.get_origin(hint) is typing.Literal
    # a Literal's own "must be 'a' or 'b'" check repeats the choices listed above
    parts.extend(m for m in dict.fromkeys(messages) if m and not (literal and re.search(r"must be (one of|')", m)))
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------------------- dataclasses


def dataclass_rows(
    cls: type,
    prefix: str,
    *,
    defaults: Any = None,
    alternatives: dict[str, Any] | None = None,
    limits: dict[str, int] | None = None,
    skip: typing.Collection[str] = (),
    notes: dict[str, str] | None = None,
) -> list[Row]:
    """One row per field of dataclass ``cls`` (nested dataclass fields recurse into ``prefix.field.``).

    Args:
        cls: The dataclass.
        prefix: Key prefix (``"model."``).
        defaults: An instance whose values are the defaults shown (default: ``cls()``).
        alternatives: ``{label: instance}`` whose differing values are shown beside the default.
        limits: ``{field path: maximum}`` checked elsewhere (``fim_predictor.checkpoint.SIZE_LIMITS``).
        skip: Field names left out.
        notes: ``{field name: text}`` appended to the description.
    """
    defaults = cls() if defaults is None else defaults
    alternatives = alternatives or {}
    hints = typing.get_type_hints(cls)
    docs = attribute_docs(cls)
    checks = dataclass_checks(cls)
    rows: list[Row] = []
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        value = getattr(defaults, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and dataclasses.is_dataclass(hints[f.name]):
            rows.extend(
                dataclass_rows(
                    type(value),
                    f"{key}.",
                    defaults=value,
                    alternatives={k: getattr(v, f.name) for k, v in alternatives.items()},
                    limits={k.split(".", 1)[1]: v for k, v in (limits or {}).items() if k.startswith(f"{f.name}.")},
                )
            )
            continue
        messages = list(checks.get(f.name, []))
        limit = (limits or {}).get(f.name)
        if limit is not None:
            messages.append(f"at most {limit}")
        default = _value(value)
        others = [f"{label}: {_value(getattr(alt, f.name))}" for label, alt in alternatives.items()]
        others = [o for o, alt in zip(others, alternatives.values(), strict=True) if getattr(alt, f.name) != value]
        if others:
            default += " (" + ", ".join(others) + ")"
        description = docs.get(f.name, "")
        if notes and f.name in notes:
            description = f"{description} {notes[f.name]}".strip()
        rows.append(
            Row(key, _type_name(hints[f.name]), _allowed_from_checks(hints[f.name], messages), default, description)
        )
    return rows


def model_rows() -> list[Row]:
    """The ``model`` section: ``model.preset`` and every :class:`~fim_predictor.model.config.FiMConfig` field."""
    from fim_predictor.checkpoint import SIZE_LIMITS
    from fim_predictor.data.presets import PRESETS
    from fim_predictor.model.config import FiMConfig, preset_config

    preset_row = Row(
        "model.preset",
        "str",
        "one of " + ", ".join(f"`{name}`" for name in PRESETS),
        "`highway`",
        "The data preset (`fim_predictor.data.presets`) the model starts from: its grid, history, future and "
        "occupancy frames, and K (10 for nuScenes, else 6). Every other `model.` key overrides that start.",
    )
    highway = preset_config("highway")
    others = {name: preset_config(name) for name in PRESET_NAMES if name != "highway"}
    return [preset_row, *dataclass_rows(FiMConfig, "model.", defaults=highway, alternatives=others, limits=SIZE_LIMITS)]


MODEL_FIXED_SAMPLE_FIELDS = (
    "history_steps",
    "future_steps",
    "long_future_steps",
    "demo_future_steps",
    "grid",
    "plan_horizon",
    "ogm_steps",
)
"""``SampleConfig`` fields a model sets itself (:meth:`FiMConfig.sample_config`): not ``data.sample`` keys."""


def sample_rows() -> list[Row]:
    """``data.sample``: the :class:`~fim_env.sample.SampleConfig` fields the model does not fix."""
    from fim_env.sample import SampleConfig
    from fim_predictor.data.presets import preset

    return dataclass_rows(
        SampleConfig,
        "data.sample.",
        defaults=preset("highway"),
        alternatives={name: preset(name) for name in PRESET_NAMES if name != "highway"},
        skip=MODEL_FIXED_SAMPLE_FIELDS,
    )


def highway_rows() -> list[Row]:
    """:class:`~fim_env.scenes.HighwayConfig`: the highway-env scene generator."""
    from fim_env.scenes import HighwayConfig

    return dataclass_rows(HighwayConfig, "")


def grid_rows() -> list[Row]:
    """:class:`~fim_env.grid.GridSpec` (the ``grid`` of a ``SampleConfig``; ``model.grid`` adds to it)."""
    from fim_env.grid import GridSpec

    return dataclass_rows(GridSpec, "")


# ---------------------------------------------------------------------------------------------------- training file

TRAINING_DESCRIPTIONS: dict[str, str] = {
    "out": "The run folder: checkpoints, logs, the resolved config (`--out` overrides it).",
    "data.history_truncation": "Share of training samples whose history is cut to a random length "
    "(`fim_predictor.training.augment`); 0 = off.",
    "data.min_history": "The shortest history (steps, the current one included) a truncated sample keeps.",
    "data.highway.env_ids": "highway-env ids the scenes are generated from (`data.source: highway`).",
    "data.highway.train_scenes": "Generated training scenes (windows), split over the env ids.",
    "data.highway.val_scenes": "Generated validation scenes, from their own seed stream (held out).",
    "data.highway.seed": "Seed of the generated scenes.",
    "data.highway.episode_seconds": "Simulated seconds per highway-env episode.",
    "data.highway.workers": "Processes that generate the scenes.",
    "optim.lr": "Peak learning rate of AdamW.",
    "optim.weight_decay": "AdamW weight decay.",
    "optim.betas": "AdamW betas.",
    "optim.warmup_steps": "Linear warm-up steps of the cosine schedule.",
    "optim.min_lr_ratio": "The cosine schedule decays to `lr * min_lr_ratio`.",
    "train.epochs": "Passes over the training split (unless `train.max_steps` or `train.time_budget` sets the length).",
    "train.best_metric": "The validation metric that picks `best.pt` (a name of the validation log, e.g. "
    "`minFDE_6`, `cv/brier-minFDE_6`).",
    "train.seed": "Seed of the model's initialisation, the data order and every random draw of the run.",
    "train.num_workers": "DataLoader worker processes.",
    "train.drop_last": "Drop the last incomplete batch of an epoch.",
    "log.tensorboard": "Write TensorBoard logs to `<out>/tensorboard/`.",
    "log.csv": "Write `<out>/train_log.csv` and `<out>/val_log.csv`.",
    "log.progress": "Show a progress bar (without it, one line per validation).",
    "log.every": "Steps between two training-log rows.",
}
"""Descriptions of the ``DEFAULTS`` keys that have no comment in the source (a comment there wins)."""


def _defaults_comments() -> dict[str, str]:
    """``{dotted key: comment}`` of the ``# ...`` comments on the lines of ``DEFAULTS`` in its source."""
    from fim_predictor.training import config as module

    source = inspect.getsource(module)
    tree = ast.parse(source)
    node = next(
        n.value
        for n in tree.body
        if isinstance(n, ast.AnnAssign | ast.Assign)
        and any(
            isinstance(t, ast.Name) and t.id == "DEFAULTS"
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target])
        )
    )
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    out: dict[str, str] = {}

    def walk(d: ast.Dict, prefix: str) -> None:
        for k, v in zip(d.keys, d.values, strict=True):
            if not isinstance(k, ast.Constant):
                continue
            key = f"{prefix}{k.value}"
            if isinstance(v, ast.Dict) and v.keys:
                walk(v, f"{key}.")
            # the comment on the value's last line (a key whose value spans lines has it at the end)
            for line in (v.end_lineno, k.lineno):
                if line in comments:
                    out[key] = comments[line]
                    break

    walk(node, "")
    return out


def training_rows() -> list[Row]:
    """Every key of the training config file except ``model.*`` and ``data.sample.*`` (see :func:`model_rows`)."""
    from fim_predictor.training import config as module

    comments = _defaults_comments()
    rows: list[Row] = []

    def type_of(name: str, default: Any) -> str:
        if name in module._NULLABLE_ANY:
            return "any (see description) or null" if default is None else f"{type(default).__name__} or null"
        if name in module._NULLABLE_INT:
            return "int or null"
        if name in module._NULLABLE_STR:
            return "str (a path) or null"
        if isinstance(default, list):
            inner = {type(v).__name__ for v in default} or {"any"}
            return f"list[{' | '.join(sorted(inner))}]".replace("|", "or")
        return type(default).__name__

    def walk(section: dict[str, Any], prefix: str) -> None:
        for key, default in section.items():
            name = f"{prefix}{key}"
            if name in ("model", "data.sample"):
                continue
            if isinstance(default, dict):
                walk(default, f"{name}.")
                continue
            allowed = []
            if name in module._CHOICES:
                allowed.append("one of " + ", ".join(f"`{c}`" for c in module._CHOICES[name]))
            if name in module._RANGES:
                text = module._RANGES[name].describe()
                allowed.append(f"each {text}" if isinstance(default, list) else text)
            description = comments.get(name) or TRAINING_DESCRIPTIONS.get(name, "")
            rows.append(Row(name, type_of(name, default), "; ".join(allowed), _value(default), description))

    walk(module.DEFAULTS, "")
    return rows


# ---------------------------------------------------------------------------------------------------- page


def table(rows: list[Row]) -> str:
    """A Markdown table of ``rows``."""
    lines = ["| key | type | allowed | default | description |", "| --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(
            f"| `{r.key}` | {_cell(r.type)} | {_cell(r.allowed)} | {_cell(r.default)} | {_cell(r.description)} |"
        )
    return "\n".join(lines)


def _sections(rows: list[Row], depth: int) -> dict[str, list[Row]]:
    groups: dict[str, list[Row]] = {}
    for r in rows:
        parts = r.key.split(".")
        groups.setdefault(".".join(parts[:depth]) if len(parts) > depth else ".".join(parts[: depth - 1]), []).append(r)
    return groups


def render() -> str:
    """The generated reference (Markdown)."""
    out: list[str] = []
    train = training_rows()
    out.append("## The training config file\n")
    out.append(
        "The sections of a `configs/*.yaml` file and of `--set KEY=VALUE` (values parsed as YAML). An unknown key "
        "is an error that lists the valid ones; every float must be finite. Source: "
        "`fim_predictor/training/config.py` (`DEFAULTS`, `_RANGES`, `_CHOICES`).\n"
    )
    for section, rows in _sections(train, 1).items():
        out.append(f"### `{section or rows[0].key}`\n")
        out.append(table(rows) + "\n")
    model = model_rows()
    out.append("## The `model` section\n")
    out.append(
        "`model.preset` picks the start (`preset_config`), every other key overrides one field of "
        "`FiMConfig` (`fim_predictor/model/config.py`), nested as in the dataclasses. The default is the `highway` "
        "preset's value; where the `av2` or `nuscenes` preset differs, its value follows in brackets. Allowed values "
        "are the checks of each dataclass's `__post_init__` and the size limits of `fim_predictor.checkpoint`.\n"
    )
    for section, rows in _sections(model, 2).items():
        out.append(f"### `{section}`\n")
        out.append(table(rows) + "\n")
    out.append("## `data.sample`\n")
    out.append(
        "Sample settings the model does not fix (`fim_env.sample.SampleConfig`; the model sets "
        + ", ".join(f"`{n}`" for n in MODEL_FIXED_SAMPLE_FIELDS)
        + "). Defaults are the `highway` preset's (`fim_predictor/data/presets.py`), other presets' in brackets. "
        "The same fields, all of them, are what `fim data build` writes into a dataset's `index.json`.\n"
    )
    out.append(table(sample_rows()) + "\n")
    out.append("## The grid (`GridSpec`)\n")
    out.append(
        "`fim_env.grid.GridSpec`: the planning grid of a sample (`fim data build --grid H W RES`) and the geometry "
        "part of `model.grid`.\n"
    )
    out.append(table(grid_rows()) + "\n")
    out.append("## The highway-env generator (`HighwayConfig`)\n")
    out.append(
        "`fim_env.scenes.HighwayConfig`, the settings of `generate_scenes` / `generate_many` in Python. The training "
        "config's `data.highway.*` and `fim data build --source highway` (`--env-ids`, `--episode-seconds`, "
        "`--seed`) set a few of them; the benchmark recipes (`configs/bench_highway_*.yaml`) set any.\n"
    )
    out.append(table(highway_rows()) + "\n")
    return "\n".join(out)


def all_rows() -> list[Row]:
    """Every row of the reference (for tests)."""
    return [*training_rows(), *model_rows(), *sample_rows(), *grid_rows(), *highway_rows()]


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:  # noqa: ARG001
    """MkDocs hook: replace :data:`MARKER` with the generated reference."""
    if MARKER not in markdown:
        return markdown
    return markdown.replace(MARKER, render())


if __name__ == "__main__":
    print(render())
