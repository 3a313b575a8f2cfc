"""`cmpc bench`: benchmarks that print ratios measured side by side in one run. ``registry`` names
the sections and runs them; ``section`` is what they share (the result, the size: full, quick or
tiny); one module a section; ``miqp_reference`` the independent MIQP solvers (SCIP, CPLEX) that
check the exact solve."""
