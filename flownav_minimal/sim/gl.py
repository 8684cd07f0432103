"""Choosing MuJoCo's offscreen OpenGL backend (``MUJOCO_GL``) before MuJoCo is imported."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

_PROBE = (
    "import mujoco, os\n"
    "r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8)\n"
    "r.render()\n"
    "os._exit(0)\n"  # skip interpreter teardown, where some GL backends print noise
)


def select_gl_backend() -> str:
    """Set ``MUJOCO_GL`` for offscreen rendering and return it.

    A value already in the environment is kept (the user's choice). Otherwise ``egl`` is tried
    in a short-lived subprocess (about a second; a GL backend that fails cannot be swapped out
    inside the process that loaded it) and ``osmesa`` is used where that fails. Both are Mesa's
    software rasteriser (llvmpipe) on a machine without a GPU. The choice is inherited by child
    processes through the environment. MuJoCo reads ``MUJOCO_GL`` when it is first imported:
    if it was imported before this ran, nothing can change any more and a warning says so.
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        warnings.warn("mujoco was imported before MUJOCO_GL was chosen; offscreen rendering may "
                      "fail. Set MUJOCO_GL=egl or osmesa, or import flownav_minimal.sim first.",
                      RuntimeWarning, stacklevel=2)
        return ""
    env = dict(os.environ, MUJOCO_GL="egl")
    try:
        ok = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                            timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    os.environ["MUJOCO_GL"] = "egl" if ok else "osmesa"
    return os.environ["MUJOCO_GL"]
