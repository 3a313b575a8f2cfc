"""The paper's experiments: scenario files (spec), flown in lockstep (lockstep, pure) or over the
real processes (stack), measured (metrics, pure) and drawn (figures); `cmpc scenario` (cli)."""
