"""``python -m mmt``: the same as the ``mmt`` command (``mmt demo`` starts its children so)."""

import sys

from mmt.cli import main

sys.exit(main())
