"""The product: scenario files, car processes, launcher, recorder, run directories, CLI."""

__version__ = "0.1.0"
