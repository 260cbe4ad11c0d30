"""The package version, the single source for pyproject and ``iavca --version``."""

__version__ = "0.1.0"
