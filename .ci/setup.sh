#!/usr/bin/env bash
# Set up everything flownav-minimal needs, in a venv beside this repo: idempotent, so the README's
# commands can run it every time. Reads the dependency lists from pyproject.toml.
#
#   bash .ci/setup.sh                      .venv: the full install (torch, training, notebooks, tests)
#   FLOWNAV_PROFILE=robot VENV=.venv310 PYTHON=python3.10 bash .ci/setup.sh
#                                          the robot's slim install (no torch) and pytest
#
# PYTHON picks the interpreter (default python3), VENV the folder (default .venv).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${VENV:-.venv}
PROFILE=${FLOWNAV_PROFILE:-full}
case "$PROFILE" in full|robot) ;; *) echo "setup.sh: FLOWNAV_PROFILE=$PROFILE: choose full or robot" >&2; exit 2;; esac
stamp=$VENV/.flownav-setup-$PROFILE-$(cat pyproject.toml .ci/setup.sh | sha256sum | cut -c1-16)
if [ -f "$stamp" ]; then exit 0; fi

# MuJoCo renders offscreen through EGL or OSMesa (Mesa's software rasteriser on a machine
# without a GPU). Install the system libraries where they are missing and apt is at hand.
if [ "$PROFILE" = full ] && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    if ! ldconfig -p | grep -q libEGL.so.1 || ! ldconfig -p | grep -q libOSMesa.so; then
        apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1 libosmesa6 libglx-mesa0 >/dev/null
    fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
pip() { "$VENV/bin/python" -m pip "$@"; }
pip install -q --upgrade pip
# tomllib is Python 3.11+; Ubuntu 22.04 (ROS 2 Humble) has 3.10, which reads TOML with tomli.
"$VENV/bin/python" -c "import tomllib" 2>/dev/null || pip install -q "tomli>=2"
read_cfg() { "$VENV/bin/python" - "$1" <<'PYEOF'
import sys
try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib
cfg = tomllib.load(open("pyproject.toml", "rb"))
key = sys.argv[1]
if key == "deps":
    print("\n".join(cfg["project"]["dependencies"] + cfg["project"]["optional-dependencies"]["dev"]
                    + cfg["project"]["optional-dependencies"]["notebooks"]))
else:
    value = cfg["tool"]["flownav-minimal"][key]
    print("\n".join(value if isinstance(value, list) else [value]))
PYEOF
}
if [ "$PROFILE" = robot ]; then
    mapfile -t deps < <(read_cfg robot; read_cfg robot-test)
    pip install -q "${deps[@]}"
else
    # torch first, so that nothing below pulls a CUDA build: a torch already in the venv is kept.
    if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
        pip install -q "$(read_cfg torch)"
    fi
    mapfile -t nodeps < <(read_cfg no-deps)
    pip install -q --no-deps "${nodeps[@]}"
    mapfile -t deps < <(read_cfg deps)
    pip install -q "${deps[@]}"
fi
pip install -q --no-deps -e .
rm -f "$VENV"/.flownav-setup-*
touch "$stamp"
