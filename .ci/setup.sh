#!/usr/bin/env bash
# Set up everything flownav-minimal needs, in .venv beside this repo: idempotent, so the README's
# commands can run it every time. Reads the dependency lists from pyproject.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=.venv
stamp=$VENV/.flownav-setup-$(cat pyproject.toml .ci/setup.sh | sha256sum | cut -c1-16)
if [ -f "$stamp" ]; then exit 0; fi

# MuJoCo renders offscreen through EGL or OSMesa (Mesa's software rasteriser on a machine
# without a GPU). Install the system libraries where they are missing and apt is at hand.
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    if ! ldconfig -p | grep -q libEGL.so.1 || ! ldconfig -p | grep -q libOSMesa.so; then
        apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1 libosmesa6 libglx-mesa0 >/dev/null
    fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
pip() { "$VENV/bin/python" -m pip "$@"; }
pip install -q --upgrade pip
read_cfg() { "$VENV/bin/python" - "$1" <<'PYEOF'
import sys, tomllib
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
# torch first, so that nothing below pulls a CUDA build: a torch already in the venv is kept.
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
    pip install -q "$(read_cfg torch)"
fi
mapfile -t nodeps < <(read_cfg no-deps)
pip install -q --no-deps "${nodeps[@]}"
mapfile -t deps < <(read_cfg deps)
pip install -q "${deps[@]}"
pip install -q --no-deps -e .
rm -f "$VENV"/.flownav-setup-*
touch "$stamp"
