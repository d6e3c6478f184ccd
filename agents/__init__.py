"""The paper's control mathematics: pure, numpy and the standard library only.

See docs/architecture.md for the module contracts.
"""
