"""The ``mmt`` command line: one entry point over the testbed's components."""

__version__ = "0.1.0"
