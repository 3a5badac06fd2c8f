#!/usr/bin/env bash
# Creates .venv/ in the repository root and installs the toolkit with its pinned dependencies.
# torch goes in first, pinned, so that nothing later can replace it with a multi-GB CUDA build.
# Usage: bash scripts/install.sh [extra ...]   e.g. `bash scripts/install.sh av2` adds the av2 cross-check extra.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null 2>&1 || python=python3
[ -x .venv/bin/python ] || "$python" -m venv .venv
pip=(.venv/bin/python -m pip --disable-pip-version-check)
"${pip[@]}" install -q -c constraints.txt "torch==2.13.0"
extras="dev"
for extra in "$@"; do extras="$extras,$extra"; done
"${pip[@]}" install -q -c constraints.txt -e ".[${extras}]"
# gymnasium 1.x ignores the gymnasium.envs entry points: a start-up hook registers FiM-Grid-v0 (fim_gym_hook.py).
site=$(.venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
echo "import fim_gym_hook; fim_gym_hook.install()" > "$site/fim_gym_hook.pth"
.venv/bin/python -c "import torch, numpy, fim_env, fim_irl, fim_predictor; print('installed: torch', torch.__version__, 'numpy', numpy.__version__)"
