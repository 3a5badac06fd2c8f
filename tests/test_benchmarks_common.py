"""benchmarks._common: where benchmark sections are written."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import REPO_ROOT

from benchmarks._common import append_results


def test_results_file_follows_fim_results(tmp_path):
    target = tmp_path / "elsewhere.md"
    code = "from benchmarks._common import RESULTS, append_results; print(RESULTS); append_results('x', title='## T')"
    env = {**os.environ, "FIM_RESULTS": str(target)}
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(target)
    assert target.read_text() == "## T\n\nx\n"
    env.pop("FIM_RESULTS")
    done = subprocess.run([sys.executable, "-c", code.split(";")[0] + "; print(RESULTS)"], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True)  # fmt: skip
    assert done.stdout.strip() == str(REPO_ROOT / "benchmarks" / "RESULTS.md")


def test_append_results_adds_a_section_once(tmp_path):
    path = tmp_path / "R.md"
    append_results("first", title="## A", path=path)
    append_results("second", title="## A", path=path)
    assert path.read_text() == "## A\n\nfirst\n\nsecond\n"


def test_machine_line_names_the_vector_isa():
    import torch

    from benchmarks._common import describe_machine, machine_info

    info = machine_info()
    assert info["cpu_isa"] == torch.backends.cpu.get_cpu_capability()
    line = describe_machine(info)
    assert f"({info['cpu_count']} CPUs, {info['cpu_isa']})" in line
    old = {k: v for k, v in info.items() if k != "cpu_isa"}  # a record written before the field was kept
    assert f"({info['cpu_count']} CPUs)," in describe_machine(old)
