"""``mmt keys generate DIR``: CURVE certificates for the remote site and its clients.

Here, not under ``services`` or ``operator_client``, because both sides use the
keys (the format is :mod:`protocol.keys`).
"""

from __future__ import annotations

import argparse


def cmd_keys_generate(args: argparse.Namespace) -> int:
    from protocol.keys import generate_keys

    created = generate_keys(args.dir, tuple(args.client or ["operator"]))
    for path in created:
        print(path)
    if not created:
        print(f"{args.dir}: every requested key exists already; nothing written")
    print(
        f"site: mmt serve remote-site --keys {args.dir}; operator: mmt operator --remote ... "
        f"--keys {args.dir} (copy {args.dir}/server.key and the client's pair to its machine)"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="CURVE keys for the remote site (generate)")
    keys_sub = p.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    g = keys_sub.add_parser(
        "generate",
        help="create a server certificate and client certificates in DIR",
        description="Create DIR/server.key(_secret), DIR/clients/NAME.key(_secret) and "
        "DIR/authorized_clients/NAME.key for each --client (default: operator). Existing "
        "keys are kept.",
    )
    g.add_argument("dir", metavar="DIR")
    g.add_argument("--client", action="append", metavar="NAME", help="client name (repeatable)")
    g.set_defaults(func=cmd_keys_generate)
