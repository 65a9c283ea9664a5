"""CURVE key files for the remote-site sockets (ZeroMQ ``zmq.auth`` certificates).

Layout of a key directory (``mmt keys generate DIR``)::

    DIR/server.key, DIR/server.key_secret        the site's certificate
    DIR/clients/NAME.key, NAME.key_secret        one certificate per client (default "operator")
    DIR/authorized_clients/NAME.key              the public keys the site accepts

The site reads ``server.key_secret`` and ``authorized_clients/`` (``--keys DIR``);
a client reads its own ``clients/NAME.key_secret`` and ``server.key``. To give a
client on another machine access, copy ``server.key`` and its own pair there;
to revoke it, delete its file from ``authorized_clients/`` and restart the site.
Secret files are written with mode 0600.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from protocol.codec import ProtocolError

SERVER = "server"
DEFAULT_CLIENT = "operator"


@dataclass(frozen=True)
class CurveKeys:
    """One side's CURVE keys (Z85 bytes) and what it needs of the peer."""

    public: bytes
    secret: bytes
    server_public: bytes  # the site's public key (equal to ``public`` on the site)
    authorized_dir: Path | None = None  # site only


def _load(path: Path) -> tuple[bytes, bytes | None]:
    import zmq.auth

    if not path.is_file():
        raise ProtocolError(f"--keys: {path} not found (run: mmt keys generate DIR)")
    try:
        public, secret = zmq.auth.load_certificate(str(path))
    except (ValueError, OSError) as exc:
        raise ProtocolError(f"--keys: {path}: not a CURVE certificate ({exc})") from None
    return public, secret


def generate_keys(
    directory: str | Path, clients: tuple[str, ...] = (DEFAULT_CLIENT,)
) -> list[Path]:
    """Create the server certificate (if missing) and one per client; returns the new files."""
    import zmq.auth

    root = Path(directory)
    (root / "clients").mkdir(parents=True, exist_ok=True)
    (root / "authorized_clients").mkdir(exist_ok=True)
    created: list[Path] = []
    if not (root / f"{SERVER}.key_secret").exists():
        pub, sec = zmq.auth.create_certificates(str(root), SERVER)
        created += [Path(pub), Path(sec)]
    for name in clients:
        if not name or "/" in name or name.startswith("."):
            raise ProtocolError(f"--client: {name!r} is not a plain file name")
        if (root / "clients" / f"{name}.key_secret").exists():
            continue
        pub, sec = zmq.auth.create_certificates(str(root / "clients"), name)
        shutil.copy(pub, root / "authorized_clients" / f"{name}.key")
        created += [Path(pub), Path(sec), root / "authorized_clients" / f"{name}.key"]
    for path in created:
        if path.name.endswith(".key_secret"):
            os.chmod(path, 0o600)
    return created


def server_keys(directory: str | Path) -> CurveKeys:
    """The site's keys and the directory of accepted client keys."""
    root = Path(directory)
    public, secret = _load(root / f"{SERVER}.key_secret")
    authorized = root / "authorized_clients"
    if not authorized.is_dir() or not any(authorized.glob("*.key")):
        raise ProtocolError(f"--keys: {authorized} holds no client keys: nobody could connect")
    return CurveKeys(public, secret or b"", public, authorized)


def client_keys(directory: str | Path, name: str = DEFAULT_CLIENT) -> CurveKeys:
    """A client's own keys and the site's public key."""
    root = Path(directory)
    public, secret = _load(root / "clients" / f"{name}.key_secret")
    server_public, _ = _load(root / f"{SERVER}.key")
    return CurveKeys(public, secret or b"", server_public)


def apply_curve(socket, keys: CurveKeys | None, server: bool) -> None:  # noqa: ANN001 - zmq.Socket
    """Turn CURVE on for ``socket`` (before bind/connect); no-op when ``keys`` is None."""
    if keys is None:
        return
    socket.curve_secretkey = keys.secret
    socket.curve_publickey = keys.public
    if server:
        socket.curve_server = True
    else:
        socket.curve_serverkey = keys.server_public


__all__ = [
    "DEFAULT_CLIENT",
    "CurveKeys",
    "apply_curve",
    "client_keys",
    "generate_keys",
    "server_keys",
]
