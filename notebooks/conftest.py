"""pytest --nbmake runs every notebook in its quick mode: the kernels inherit these variables.

One compute thread per kernel: nbmake's kernels run beside pytest and whatever else the machine
runs, and on a busy 2-core machine torch with 2 threads ran 10 to 20 times slower than with 1
(notebooks 6 and 7 then passed nbmake's 300 s cell timeout while a training ran beside CI).
FLOWNAV_NOTEBOOK_THREADS chooses another count.
"""

import os

os.environ["FLOWNAV_QUICK"] = "1"
threads = os.environ.get("FLOWNAV_NOTEBOOK_THREADS", "1")
for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[name] = threads
