"""`cmpc campaign`: encounter Monte Carlo with risk ratios: the model (pure), the runner, the report."""
