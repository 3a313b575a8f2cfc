"""`cmpc bench`: benchmarks that print ratios measured side by side in one run (sections), the
exact solve in the loop (solver), and the independent MIQP references SCIP and CPLEX (miqp_reference)."""
