#!/usr/bin/env bash
# The reference side of the parity suite: Safety-Gymnasium 1.0.0 with MuJoCo
# 2.3.3 from PyPI, in a venv of its own (default /var/tmp/safepix-parity-venv).
#
# The working recipe (2026-12-15):
# - Python 3.10: under 3.11 safety_gymnasium's dataclasses (numpy arrays as
#   defaults) fail to import ("mutable default ... is not allowed").
# - safety-gymnasium itself with --no-deps: it pins pygame==2.1.0, which has
#   no wheel for this Python and is only its human-render window; then its
#   other pins by hand, numpy below 2 (gymnasium 0.28.1 predates numpy 2).
set -euo pipefail
VENV="${SAFEPIX_PARITY_VENV:-/var/tmp/safepix-parity-venv}"
PY="${PYTHON310:-}"
if [ -z "$PY" ]; then
    for c in python3.10 "$HOME/.pyenv/versions/3.10.13/bin/python"; do
        if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; assert sys.version_info[:2] == (3, 10)' 2>/dev/null; then
            PY="$c"
            break
        fi
    done
fi
[ -n "$PY" ] || { echo "parity: needs Python 3.10 (set PYTHON310=/path/to/python3.10)" >&2; exit 1; }
if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/pip" install -q --disable-pip-version-check --no-deps "safety-gymnasium==1.0.0"
"$VENV/bin/pip" install -q --disable-pip-version-check \
    "gymnasium==0.28.1" "gymnasium-robotics==1.2.2" "mujoco==2.3.3" \
    "xmltodict>=0.13.0" "pyyaml>=6.0" "imageio>=2.27.0" "numpy<2"
"$VENV/bin/python" -c 'import safety_gymnasium, mujoco; print("parity: safety_gymnasium", safety_gymnasium.__version__, "mujoco", mujoco.__version__)' 2>/dev/null
echo "parity: reference venv ready: $VENV"
