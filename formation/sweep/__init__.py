"""Parameter sweeps: the plan of jobs, their execution, the results table and its figures."""
