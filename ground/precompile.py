"""Compile the solver's kernels into numba's on-disk cache: ``python -m ground.precompile``.

The first compile of the search's kernels takes about a minute on this machine; numba caches them
beside their modules (``fc/cmpc/__pycache__``), and every later process loads them in about a second.
``make`` runs this once after installing, so that no test, demo or `cmpc fc` start pays the minute.
"""

from __future__ import annotations

import time


def main() -> None:
    from fc.cmpc.config import load_cmpc_config
    from fc.cmpc.controller import Controller

    t0 = time.perf_counter()
    Controller(load_cmpc_config(), "cmpc", ("constant-velocity", "ballistic")).warm_up()
    print(f"cmpc: solver kernels compiled and cached in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
