"""The docs site: it builds with warnings as errors, its config reference is complete, and its commands run.

Convention for the pages under ``docs/`` (``docs/guides/docs.md`` says the same for writers):

- Every fenced ``bash`` or ``python`` block is marked by an HTML comment on the line just before its fence:
  ``<!-- docs-test: fast -->`` (run in CI by :func:`test_page_fast_blocks`), ``<!-- docs-test: slow -->`` (run with
  ``pytest -m slow`` by :func:`test_page_all_blocks`, which runs the page's fast and slow blocks in order) or, only
  where a command cannot run in a test, ``<!-- docs-test: manual REASON -->`` (it needs a GPU lease, or it commits to
  the repository; the reason is required). An unmarked block fails :func:`test_every_block_is_marked`.
- A page's blocks run in order in one scratch folder that looks like the repository root: ``.venv``, the packages,
  ``benchmarks``, ``scripts``, ``tests``, ``docs``, ``mkdocs.yml`` and the packaging files are links to the
  repository, ``configs/`` is a copy, and ``../shared/data`` is a copy of the shared real data (found as the other
  tests find it: ``$FIM_SHARED_DATA`` or ``../shared/data``). So commands run exactly as written, and what they write
  (``runs/``, ``data_shards/``, pictures) lands in the scratch folder. Commands must not write into the linked
  source folders (pass ``--out-json`` / ``--out-png`` to ``fim predict``, whose defaults lie beside the scene file).
- ``bash`` blocks run with ``bash -e -o pipefail``; ``python`` blocks run as a file with the test's interpreter
  (the project's ``.venv/bin/python``), each a program of its own. ``OMP_NUM_THREADS=1`` and ``MKL_NUM_THREADS=1``
  are set, and ``MPLBACKEND=Agg``.
- ``docs/install`` commands that install are slow: ``bash scripts/install.sh`` runs in a copy of the working tree
  (tracked and untracked files, no ``.venv``) so that it cannot touch the project's environment.

Runtime (2-core CPU, 2026-12): the strict build about 20 s; the fast blocks of every page about 1.5 minutes on an
idle machine (the six heaviest pages 62 s of it), but 930 s beside two other jobs on the two cores.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import REPO_ROOT, shared_data_root

DOCS = REPO_ROOT / "docs"
MARK = re.compile(r"^<!--\s*docs-test:\s*(fast|slow|manual)\b\s*(.*?)\s*-->\s*$")
FENCE = re.compile(r"^(`{3,}|~{3,})\s*([\w+-]*)")
RUN_LANGUAGES = {"bash": "bash", "sh": "bash", "shell": "bash", "python": "python", "py": "python"}
LINKED = (
    ".venv",
    "fim_env",
    "fim_irl",
    "fim_predictor",
    "fim_gym_hook.py",
    "benchmarks",
    "scripts",
    "tests",
    "docs",
    "mkdocs.yml",
    "setup.cfg",
    "pyproject.toml",
    "README.md",
    "constraints.txt",
    "ruff.toml",
)
FAST_TIMEOUT = 300
SLOW_TIMEOUT = 4 * 3600


@dataclass(frozen=True)
class Block:
    """One fenced code block of a page."""

    page: str
    line: int
    language: str
    mark: str | None
    reason: str
    code: str

    @property
    def runs(self) -> bool:
        return RUN_LANGUAGES.get(self.language) is not None

    def __str__(self) -> str:
        return f"{self.page}:{self.line} ({self.language}, {self.mark})"


def pages() -> list[Path]:
    """Every Markdown page of the site (``docs/hooks`` holds code, not pages)."""
    return sorted(p for p in DOCS.rglob("*.md") if "hooks" not in p.relative_to(DOCS).parts)


def blocks(page: Path, root: Path = DOCS) -> list[Block]:
    """The fenced code blocks of ``page`` (a page under ``root``) with their marks."""
    lines = page.read_text(encoding="utf-8").splitlines()
    out: list[Block] = []
    i = 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        fence, language = match.group(1), match.group(2).lower()
        end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith(fence)), None)
        assert end is not None, f"{page}:{i + 1}: unclosed code fence"
        previous = next((lines[j] for j in range(i - 1, -1, -1) if lines[j].strip()), "")
        mark = MARK.match(previous.strip())
        out.append(
            Block(
                page=str(page.relative_to(root)),
                line=i + 1,
                language=language,
                mark=mark.group(1) if mark else None,
                reason=mark.group(2) if mark else "",
                code="\n".join(lines[i + 1 : end]) + "\n",
            )
        )
        i = end + 1
    return out


def runnable(page: Path) -> list[Block]:
    return [b for b in blocks(page) if b.runs]


def page_id(page: Path) -> str:
    return str(page.relative_to(DOCS))


# ------------------------------------------------------------------------------------------------ scratch folders


@pytest.fixture(scope="session")
def shared_copy(tmp_path_factory) -> Path:
    """A copy of the shared real data (commands may write beside a scene file; the original stays untouched)."""
    root = shared_data_root()
    if not root.is_dir():
        pytest.skip(f"shared data folder {root} not found (set FIM_SHARED_DATA)")
    target = tmp_path_factory.mktemp("shared") / "data"
    shutil.copytree(root, target)
    return target


def scratch_root(base: Path, shared: Path) -> Path:
    """``base/work``: a folder that looks like the repository root; ``base/shared/data`` is the shared data."""
    work = base / "work"
    work.mkdir()
    for name in LINKED:
        if (REPO_ROOT / name).exists():
            (work / name).symlink_to(REPO_ROOT / name)
    shutil.copytree(REPO_ROOT / "configs", work / "configs")
    (base / "shared").mkdir()
    (base / "shared" / "data").symlink_to(shared)
    return work


def fresh_copy(base: Path) -> Path:
    """A copy of the working tree (tracked and untracked, not ignored, files) without ``.venv``."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO_ROOT, capture_output=True, check=True
    ).stdout.split(b"\0")
    work = base / "fresh"
    for name in filter(None, (f.decode() for f in files)):
        source = REPO_ROOT / name
        if source.is_file():
            (work / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, work / name)
    return work


def run_block(block: Block, cwd: Path, timeout: float) -> None:
    """Run one block in ``cwd``; fail with its output when it exits non-zero."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    env["MPLCONFIGDIR"] = str(cwd / ".mpl")
    env.pop("FIM_SHARED_DATA", None)  # the pages name ../shared/data; the scratch folder has it
    env["FIM_RESULTS"] = str(cwd / "RESULTS.md")  # a benchmark's section lands there, not in the repository's file
    if RUN_LANGUAGES[block.language] == "bash":
        command = ["bash", "-e", "-o", "pipefail", "-c", block.code]
    else:
        script = cwd / f".block_{block.line}.py"
        script.write_text(block.code, encoding="utf-8")
        command = [sys.executable, str(script)]
    try:
        done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as error:
        pytest.fail(f"{block}: still running after {timeout} s\n{error.stdout}\n{error.stderr}")
    if done.returncode != 0:
        output = f"--- stdout\n{done.stdout}\n--- stderr\n{done.stderr}"
        pytest.fail(f"{block} exited {done.returncode}\n--- code\n{block.code}{output}")


# ------------------------------------------------------------------------------------------------ tests


def test_every_block_is_marked():
    unmarked = [str(b) for p in pages() for b in runnable(p) if b.mark is None]
    assert not unmarked, f"code blocks without a <!-- docs-test: fast|slow --> mark: {unmarked}"
    no_reason = [str(b) for p in pages() for b in runnable(p) if b.mark == "manual" and not b.reason]
    assert not no_reason, f"manual blocks must say why they cannot run: {no_reason}"
    assert sum(b.mark == "fast" for p in pages() for b in runnable(p)) >= 20


def test_blocks_parser_reads_marks(tmp_path):
    page = tmp_path / "p.md"
    page.write_text(
        "text\n\n<!-- docs-test: fast -->\n```bash\necho 1\n```\n\n```python\nx = 1\n```\n"
        "<!-- docs-test: manual needs a GPU -->\n```bash\nnvidia-smi\n```\n```yaml\na: 1\n```\n"
    )
    found = blocks(page, root=tmp_path)
    assert [(b.language, b.mark, b.line) for b in found] == [
        ("bash", "fast", 4),
        ("python", None, 8),
        ("bash", "manual", 12),
        ("yaml", None, 15),
    ]
    assert found[0].code == "echo 1\n" and found[2].reason == "needs a GPU" and not found[3].runs


def _load_hook(name: str):
    spec = importlib.util.spec_from_file_location(f"docs_hook_{name}", DOCS / "hooks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _flat_keys(tree: dict, prefix: str = "") -> set[str]:
    keys = set()
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            keys |= _flat_keys(value, f"{prefix}{key}.")
        else:
            keys.add(f"{prefix}{key}")
    return keys


def test_config_reference_covers_every_key():
    import dataclasses

    from fim_env.sample import SampleConfig
    from fim_env.scenes import HighwayConfig
    from fim_predictor.checkpoint import model_config_to_dict
    from fim_predictor.model.config import preset_config
    from fim_predictor.training.config import DEFAULTS

    hook = _load_hook("config_reference")
    rows = {r.key: r for r in hook.all_rows()}
    training = {k for k in _flat_keys(DEFAULTS) if not k.startswith(("model", "data.sample"))}
    model = {f"model.{k}" for k in _flat_keys(model_config_to_dict(preset_config("highway")))}
    sample = {f"data.sample.{f.name}" for f in dataclasses.fields(SampleConfig)} - {
        f"data.sample.{n}" for n in hook.MODEL_FIXED_SAMPLE_FIELDS
    }
    highway = {f.name for f in dataclasses.fields(HighwayConfig)}
    missing = (training | model | sample | highway | {"model.preset"}) - set(rows)
    assert not missing, f"keys missing from the configuration reference: {sorted(missing)}"
    undocumented = sorted(k for k, r in rows.items() if not r.description.strip())
    assert not undocumented, f"keys without a description (a docstring Attributes entry or a comment): {undocumented}"
    assert rows["optim.min_lr_ratio"].allowed == "in [0, 1]"
    assert rows["train.precision"].allowed == "one of `fp32`, `bf16`, `auto`"
    assert "must be >= 1" in rows["model.decoder.num_modes"].allowed
    assert rows["model.decoder.num_modes"].default == "`6` (nuscenes: `10`)"
    assert "positive number" in rows["record_hz"].allowed  # a check inside a loop over a dict of fields
    text = hook.render()
    assert "| `model.grid.height` |" in text and "\n| --- | --- | --- | --- | --- |\n" in text


def test_sphinx_roles_become_optional_references():
    hook = _load_hook("sphinx_roles")
    html = hook.convert("see :class:<code>~fim_env.grid.GridSpec</code> and :func:<code>fim_irl.maxent_nll</code>")
    assert '<autoref identifier="fim_env.grid.GridSpec" optional><code>GridSpec</code></autoref>' in html
    assert '<autoref identifier="fim_irl.maxent_nll" optional><code>fim_irl.maxent_nll</code></autoref>' in html


def _mkdocs(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    mkdocs = Path(sys.executable).with_name("mkdocs")
    return subprocess.run([str(mkdocs), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_site_builds_strict(tmp_path):
    """``mkdocs build --strict``: any warning (a broken link, a docstring griffe cannot parse) fails the build."""
    done = _mkdocs("build", "--strict", "--site-dir", str(tmp_path / "site"), cwd=REPO_ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "WARNING" not in done.stderr, done.stderr
    site = tmp_path / "site"
    reference = (site / "reference" / "configuration" / "index.html").read_text(encoding="utf-8")
    assert "<code>model.decoder.head</code>" in reference and "<code>train.time_budget</code>" in reference
    api = (site / "reference" / "api" / "fim_irl" / "index.html").read_text(encoding="utf-8")
    assert 'id="fim_irl.soft_value_iteration"' in api
    assert ":class:" not in api


def test_strict_build_fails_on_broken_link_and_bad_docstring(tmp_path):
    """The site's own settings turn a broken link and an unparsable docstring into a failed build."""
    import yaml

    config = yaml.load((REPO_ROOT / "mkdocs.yml").read_text(encoding="utf-8"), Loader=yaml.Loader)  # noqa: S506
    config["docs_dir"] = str(tmp_path / "docs")
    config["nav"] = ["index.md"]
    config["hooks"] = [str(DOCS / "hooks" / "sphinx_roles.py")]
    config["plugins"][-1]["mkdocstrings"]["handlers"]["python"]["paths"] = [str(tmp_path)]
    (tmp_path / "docs").mkdir()
    (tmp_path / "badpkg.py").write_text(
        'def f(a: int) -> int:\n    """Do.\n\n    Args:\n        b: no such.\n    """\n'
    )
    (tmp_path / "docs" / "index.md").write_text("# x\n\nSee [there](missing.md).\n\n::: badpkg\n")
    (tmp_path / "mkdocs.yml").write_text(yaml.safe_dump(config), encoding="utf-8")
    done = _mkdocs("build", "--strict", "--site-dir", str(tmp_path / "site"), cwd=tmp_path)
    assert done.returncode != 0
    assert "missing.md" in done.stderr and "'b'" in done.stderr, done.stderr


FAST_PAGES = [p for p in pages() if any(b.mark == "fast" for b in runnable(p))]
SLOW_PAGES = [p for p in pages() if any(b.mark == "slow" for b in runnable(p))]


@pytest.mark.parametrize("page", FAST_PAGES, ids=page_id)
def test_page_fast_blocks(page, tmp_path, shared_copy):
    """The page's fast blocks, in order, in one scratch folder."""
    work = scratch_root(tmp_path, shared_copy)
    for block in runnable(page):
        if block.mark == "fast":
            run_block(block, work, FAST_TIMEOUT)


@pytest.mark.slow
@pytest.mark.timeout(0)  # not the suite's 900 s: each block has its own SLOW_TIMEOUT
@pytest.mark.parametrize("page", SLOW_PAGES, ids=page_id)
def test_page_all_blocks(page, tmp_path, shared_copy):
    """All the page's fast and slow blocks, in order; an installing block runs in a fresh copy of the tree."""
    work = scratch_root(tmp_path, shared_copy)
    for block in runnable(page):
        if block.mark == "manual":
            continue
        if "scripts/install.sh" in block.code:
            run_block(block, fresh_copy(tmp_path), SLOW_TIMEOUT)
        else:
            run_block(block, work, SLOW_TIMEOUT if block.mark == "slow" else FAST_TIMEOUT)
