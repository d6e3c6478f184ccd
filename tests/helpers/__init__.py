"""Helpers shared by the tests: starting runs and processes, namespaces, the secure router,
compose services, bus peers, the outage harness and the linear observer model."""
