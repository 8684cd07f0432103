"""pytest --nbmake runs every notebook in its quick mode: the kernels inherit this variable."""

import os

os.environ["FLOWNAV_QUICK"] = "1"
