"""Launching a scenario: the launcher of a distributed run, the one-process run, the faults it
applies on schedule, and the bus plan of crowded runs."""
