import subprocess
import sys
from pathlib import Path

import pytest

from fim_predictor.cli import main as fim_main
from fim_predictor.demo import main as demo_main

VENV_BIN = Path(sys.executable).parent


def test_fim_help_lists_commands(capsys):
    assert fim_main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "demo" in out and "data" in out
    assert fim_main([]) == 2


def test_fim_unknown_command():
    with pytest.raises(SystemExit):
        fim_main(["nonsense"])


@pytest.mark.parametrize("args", [["demo", "--help"], ["data", "--help"], ["data", "build", "--help"]])
def test_subcommand_help(args, capsys):
    with pytest.raises(SystemExit) as info:
        fim_main(args)
    assert info.value.code == 0 and "usage" in capsys.readouterr().out


def test_console_script_installed():
    script = VENV_BIN / "fim"
    if not script.exists():
        pytest.skip("fim console script not installed in this interpreter's environment")
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "demo" in result.stdout


def test_demo_writes_picture(tmp_path, shared_data, monkeypatch, capsys):
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path / "mpl"))
    assert demo_main(["--out", str(tmp_path / "demo"), "--data", str(shared_data)]) == 0
    png = tmp_path / "demo" / "scenes.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000
    out = capsys.readouterr().out
    assert "Argoverse 2 (real)" in out and "nuScenes" in out and "intersection-v0" in out
    assert not list((tmp_path / "demo").glob(".*.tmp"))
