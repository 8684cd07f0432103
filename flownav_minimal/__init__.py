"""flownav-minimal: an educational reference implementation of FlowNav.

The whole model is in `flownav_minimal.model`; `flownav_minimal.policy` runs it on a camera
stream. The command line is `python -m flownav_minimal --help`.
"""

from .model import FlowNav, FlowNavConfig, load_checkpoint, preprocess, save_checkpoint
from .policy import StreamingPolicy

__all__ = ["FlowNav", "FlowNavConfig", "StreamingPolicy", "load_checkpoint", "preprocess", "save_checkpoint"]
__version__ = "0.1.0"
