"""The package version, in one place (``taichi_flow.__version__``, ``config.json``, ``--version``)."""

__version__ = "0.1.0"
