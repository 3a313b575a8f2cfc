"""Everything an operator runs: `cmpc` (ground/cli.py) is the entry point of every process.

Rooms by job: traffic/ (simulated intruders), monitor/ (the ground station), scenario/ (the paper's
experiments, one ownship or a fleet), campaign/ (sampled encounters and their statistics), soak/ (the
long run under faults, and the fault relays), bench/ (benchmarks, a module a section); the CLI and
the plumbing they share (ports, signals, the router, the worker pool, progress, the kernels'
precompilation) at this level.
"""
