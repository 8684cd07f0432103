"""flownav-minimal: an educational reference implementation of FlowNav.

The whole model is in `flownav_minimal.model`, its file formats (checkpoints, config YAML,
released and depth-prior weights) in `flownav_minimal.weights`; `flownav_minimal.policy` runs
it on a camera stream. The command line is `python -m flownav_minimal --help`.

The names below are imported on first use (PEP 562 `__getattr__`), not when the package is:
a robot runs `flownav_minimal.deploy` on ONNX Runtime without torch installed, and
`import flownav_minimal.deploy` must not pull in the model.
"""

from importlib import import_module

_EXPORTS = {"FlowNav": "model", "FlowNavConfig": "model", "preprocess": "model",
            "build": "weights", "load_checkpoint": "weights", "load_flownav": "weights",
            "save_checkpoint": "weights", "StreamingPolicy": "policy"}

__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
