"""The testbed's version: read from the installed package's metadata.

``pyproject.toml`` holds the only literal version. Installed (``pip install .``
or ``-e .``), the version comes from the distribution's metadata; run from a
source tree that was never installed, it is read from the ``pyproject.toml``
next to the packages; if neither is there it is ``0+unknown``.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

#: The distribution name in ``pyproject.toml``.
DISTRIBUTION = "mmt-testbed"
#: The version reported when neither metadata nor a source tree says what it is.
UNKNOWN_VERSION = "0+unknown"


def package_version(pyproject: Path | None = None) -> str:
    """The installed version; else the source tree's ``pyproject.toml``; else
    :data:`UNKNOWN_VERSION`."""
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        pass
    return source_tree_version(pyproject)


def source_tree_version(pyproject: Path | None = None) -> str:
    """``project.version`` of ``pyproject`` (default: the one next to the packages)
    when it describes :data:`DISTRIBUTION`, else :data:`UNKNOWN_VERSION`."""
    import tomllib  # only needed when the package is not installed

    path = pyproject or Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        project = tomllib.loads(path.read_text()).get("project", {})
    except (OSError, ValueError):
        return UNKNOWN_VERSION
    if project.get("name") != DISTRIBUTION or not isinstance(project.get("version"), str):
        return UNKNOWN_VERSION
    return project["version"]


__version__ = package_version()
