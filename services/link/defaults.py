"""Default endpoints of the link emulator (no imports: the CLI reads them at parser time)."""

#: The remote site's default base endpoint (``mmt serve remote-site``).
DEFAULT_SITE = "tcp://127.0.0.1:5560"
#: Where the relay's operator side listens by default: P, P+1, P+2 = 5570, 5571, 5572.
DEFAULT_BIND = "tcp://127.0.0.1:5570"
#: Where the delayed HTTP service listens by default (``--http-bind``).
DEFAULT_HTTP_BIND = "127.0.0.1:8570"
#: The profile ``mmt serve link`` uses without ``--profile`` (the demo's default).
DEFAULT_PROFILE = "intercontinental"
