"""The ``mmt`` command line: one entry point over the testbed's components.

``__version__`` is :data:`protocol.version.__version__` (read from the package
metadata; ``pyproject.toml`` holds the only literal version).
"""

from protocol.version import __version__

__all__ = ["__version__"]
