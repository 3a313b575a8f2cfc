"""Everything an operator runs: `cmpc` (ground/cli.py) is the entry point of every process.

Rooms by job: traffic/ (simulated intruders), monitor/ (the ground station), scenario/ (the paper's
experiments), bench/ (benchmarks); the CLI and the plumbing they share (ports, signals, the router,
the kernels' precompilation) at this level.
"""
