#!/usr/bin/env bash
# A user's minimal install: a fresh virtual environment with only torch preinstalled, then
# `pip install .` (the core dependencies, no extras); it must import torchgpe and run the
# README's example.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="$(mktemp -d)/venv"
python -m venv "$venv"
"$venv/bin/python" -m pip install -q torch==2.13.0
"$venv/bin/python" -m pip install -q .
python - "$venv" <<'PY'
import pathlib, re, subprocess, sys
code = re.search(r"## A grasp offset from your own readings\n\n```python\n(.*?)```",
                 pathlib.Path("README.md").read_text(), re.S).group(1)
out = subprocess.run([sys.argv[1] + "/bin/python", "-c", code], cwd="/", check=True,
                     capture_output=True, text=True).stdout
assert "CONVERGED" in out, out
print("minimal install: README example ran:", out.strip().splitlines()[-1])
PY
"$venv/bin/python" -c "import cvxpy" 2>/dev/null && { echo "cvxpy is installed by the core" >&2; exit 1; }
"$venv/bin/python" -c "
import torchgpe as tg
try:
    tg.ContactForceLayer(1, 6, 0.5, solver='MOREAU')
except ImportError as e:
    assert 'torchgpe[cvxpy]' in str(e), e
    print('minimal install: missing extra named:', e)
else:
    raise SystemExit('the MOREAU backend ran without its extra')
"
rm -rf "$(dirname "$venv")"
