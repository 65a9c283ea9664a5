"""``mmt``: the testbed's command line.

Each component registers its own subcommands through a ``register(subparsers)``
function in its ``cli`` module (``tessellator.cli``, ``services.cli``,
``operator_client.cli``); benchmarks live under :mod:`mmt.bench`. Errors that
are the user's (bad files, bad numbers) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from protocol.errors import USER_ERRORS
from protocol.version import __version__

#: Modules that contribute subcommands; a component that is not present is skipped.
COMMAND_MODULES = (
    "tessellator.cli",
    "services.cli",
    "operator_client.cli",
    "operator_client.viewer.cli",
    "operator_client.devices.falcon.cli",
    "mmt.keys",
    "operator_client.survey.cli",
    "mmt.bench",
    "mmt.reproduce",
    "mmt.experiments.cli",
    "mmt.demo",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mmt",
        description="Model-mediated teleoperation testbed: certified NURBS tessellation, "
        "1 kHz haptics, remote site and link emulation.",
    )
    parser.add_argument("--version", action="version", version=f"mmt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as exc:
        print(f"mmt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mmt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
