"""``mmt demo`` (the whole pipeline on one machine) and ``mmt container`` (one compose service).

* :mod:`mmt.demo.launcher` - starts and supervises the processes, shows the live status,
  writes the summary;
* :mod:`mmt.demo.supervisor` - child processes in their own process groups, stopped
  SIGINT -> SIGTERM -> SIGKILL;
* :mod:`mmt.demo.status` - what the terminal shows (telemetry and the operator's lines);
* :mod:`mmt.demo.summary` - the end-of-run numbers from the recording;
* :mod:`mmt.demo.settings` - ``MMT_*`` environment configuration (pydantic-settings);
* :mod:`mmt.demo.container` - the entry point of every service in ``docker-compose.yml``.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from mmt.demo.container import add_parser as add_container
    from mmt.demo.launcher import add_parser as add_demo

    add_demo(sub)
    add_container(sub)
