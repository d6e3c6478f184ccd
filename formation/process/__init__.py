"""The processes of a distributed run: the car (real-time and virtual-clock loops), the
recorder, the router, and what they exchange (telemetry, receipts)."""
