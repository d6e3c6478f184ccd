"""Parameter sweeps: the plan of jobs, their execution, the results table and its figures."""

SCHEDULER_TIMEOUT_S = 10.0  # formation sweep --scheduler-timeout: connecting to the scheduler, s
