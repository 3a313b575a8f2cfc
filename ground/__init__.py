"""Everything an operator runs; `cmpc` (ground/cli.py) is the entry point of every process.

Set before numpy loads (this package is imported first by `cmpc` and `python -m ground.cli`):
OpenBLAS's worker threads spin while they wait for work, and the controller's many small matrix
products kept one spinning all the time -- `cmpc fc` used 113 % CPU instead of 15 % (measured),
starving the other processes of a flight on 2 cores. Small matrices gain nothing from BLAS threads.
A user's own setting wins.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
