"""Child processes of ``mmt demo``: start, watch, stop - no orphans.

Each child is ``sys.executable -m mmt ...`` in its **own session** (so its own
process group, ``start_new_session=True``): a terminal's Ctrl-C reaches only
the supervisor, which then stops the children itself, group by group - the
operator's haptic process and the tessellation workers are in their parent's
group and go with it. Stopping is SIGINT to the child itself (every ``mmt``
command treats it as Ctrl-C and shuts down its own helpers: the operator stops
its haptic process, uvicorn its workers), then SIGTERM and SIGKILL to the whole
group after grace periods. SIGINT goes to the leader only because a haptic
process that got it too would die mid-tick instead of being stopped.

Output: two reader threads per child keep the last lines of stdout and stderr
(what a crash report shows), copy everything into ``LOG_DIR/NAME.log`` and hand
each line to callbacks (the live status parses them).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

#: Seconds a child gets after SIGINT, then after SIGTERM, before the next signal.
GRACE_INT_S = 20.0  # the operator writes its metrics, recording and timing plot on the way out
GRACE_TERM_S = 3.0

LineCallback = Callable[[str, str, str], None]  # (child name, "out" | "err", line)


class ChildFailed(RuntimeError):
    """A child exited on its own (crash) or never became ready; the message names it."""

    def __init__(self, child: Child, what: str) -> None:
        self.child = child
        tail = child.tail()
        msg = f"{child.name} {what}"
        if tail:
            msg += "; its last lines:\n" + "\n".join(f"  {child.name}| {x}" for x in tail)
        super().__init__(msg)


@dataclass
class Child:
    """One ``mmt`` subprocess."""

    name: str
    argv: list[str]
    log_path: Path | None = None
    process: subprocess.Popen | None = None
    lines: deque = field(default_factory=lambda: deque(maxlen=400))
    err_lines: deque = field(default_factory=lambda: deque(maxlen=40))
    started_at: float = 0.0
    stopping: bool = False  # we asked it to stop: its exit is not a crash
    signals: list[str] = field(default_factory=list)  # what stop() had to send
    _cond: threading.Condition = field(default_factory=threading.Condition)
    _readers: list[threading.Thread] = field(default_factory=list)
    _log = None

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    @property
    def returncode(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def tail(self, n: int = 12) -> list[str]:
        """The last ``n`` lines it wrote to stderr (stdout if it wrote none there)."""
        with self._cond:
            src = self.err_lines if self.err_lines else self.lines
            return list(src)[-n:]

    def wait_for(self, pattern: str | re.Pattern, timeout: float) -> re.Match:
        """The first output line matching ``pattern`` (either stream; earlier lines count).

        :class:`ChildFailed` if the child exits first or ``timeout`` passes.
        """
        rx = re.compile(pattern) if isinstance(pattern, str) else pattern
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                for line in list(self.lines)[seen:]:
                    m = rx.search(line)
                    if m:
                        return m
                seen = len(self.lines)
                if self.returncode is not None:
                    raise ChildFailed(self, f"exited with status {self.returncode} while starting")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ChildFailed(self, f"not ready after {timeout:g} s")
                self._cond.wait(min(left, 0.2))


@contextmanager
def _sigint_not_ignored():
    """Children started inside get SIGINT's default action even if this process ignores it.

    An ignored signal stays ignored across exec, and a shell's background job (a script's
    ``mmt demo &``, a CI runner's) starts with SIGINT ignored: its children would then
    shrug off the SIGINT that :meth:`Supervisor.stop` sends, and lose the grace period in
    which they write their outputs. A *handled* signal is reset to the default by exec,
    so Python's own handler is installed for the moment of the start (main thread only:
    elsewhere signal dispositions cannot be changed; the children run in their own
    sessions, so no terminal Ctrl-C reaches them either way)."""
    ignored = (
        threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    )
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


class Supervisor:
    """Starts children, notices the first one that dies, stops them all."""

    def __init__(
        self,
        log_dir: Path | None = None,
        on_line: LineCallback | None = None,
        env: dict[str, str] | None = None,
        grace_int_s: float = GRACE_INT_S,
        grace_term_s: float = GRACE_TERM_S,
    ) -> None:
        self.grace = (grace_int_s, grace_term_s)
        self.children: list[Child] = []
        self.log_dir = log_dir
        self.on_line = on_line
        self.env = env

    def start(self, name: str, args: Sequence[str], program: Sequence[str] | None = None) -> Child:
        """Start ``python -m mmt ARGS`` (or ``PROGRAM ARGS``) as ``name`` in its own session."""
        argv = [*(program or (sys.executable, "-m", "mmt")), *args]
        child = Child(name, argv)
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            child.log_path = self.log_dir / f"{name}.log"
            child._log = open(child.log_path, "a", buffering=1, encoding="utf-8")  # noqa: SIM115
            child._log.write(f"$ {' '.join(argv)}\n")
        env = dict(os.environ if self.env is None else self.env)
        env["PYTHONUNBUFFERED"] = "1"  # status lines as they happen, not at exit
        with _sigint_not_ignored():
            child.process = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                start_new_session=True,
                env=env,
                text=True,
                errors="replace",
                bufsize=1,
            )
        child.started_at = time.monotonic()
        for stream, kind in ((child.process.stdout, "out"), (child.process.stderr, "err")):
            t = threading.Thread(
                target=self._read, args=(child, stream, kind), name=f"demo-{name}-{kind}"
            )
            t.daemon = True
            t.start()
            child._readers.append(t)
        self.children.append(child)
        return child

    def _read(self, child: Child, stream, kind: str) -> None:
        for raw in stream:
            line = raw.rstrip("\n")
            with child._cond:
                child.lines.append(line)
                if kind == "err":
                    child.err_lines.append(line)
                if child._log is not None:
                    child._log.write(f"{kind}| {line}\n")
                child._cond.notify_all()
            if self.on_line is not None:
                try:
                    self.on_line(child.name, kind, line)
                except Exception:  # a status display bug must not kill a reader
                    pass
        stream.close()

    def crashed(self) -> Child | None:
        """The first child that exited without being asked to (None if all run)."""
        for child in self.children:
            if not child.stopping and child.returncode is not None:
                return child
        return None

    def stop(self, children: Sequence[Child] | None = None) -> None:
        """SIGINT every child's process group, then SIGTERM, then SIGKILL; wait for all."""
        todo = [c for c in (self.children if children is None else children) if c.process]
        for c in todo:
            c.stopping = True
        for sig, grace in zip((signal.SIGINT, signal.SIGTERM), self.grace, strict=True):
            alive = [c for c in todo if c.returncode is None]
            for c in alive:
                _signal_group(c, sig, leader_only=sig == signal.SIGINT)
            deadline = time.monotonic() + grace
            while any(c.returncode is None for c in alive) and time.monotonic() < deadline:
                time.sleep(0.05)
        for c in todo:
            if c.returncode is None:
                _signal_group(c, signal.SIGKILL)
                c.process.wait()
            # the group's other members (haptic process, pool workers) go too
            _signal_group(c, signal.SIGKILL, quiet=True)
            for t in c._readers:
                t.join(timeout=2)
            if c._log is not None:
                c._log.write(f"exit status {c.returncode}\n")
                c._log.close()
                c._log = None


def _signal_group(child: Child, sig: int, quiet: bool = False, leader_only: bool = False) -> None:
    try:
        if leader_only:
            os.kill(child.process.pid, sig)
        else:
            os.killpg(child.process.pid, sig)  # session leader: pgid == pid
    except (ProcessLookupError, PermissionError):
        return
    if not quiet:
        child.signals.append(signal.Signals(sig).name)


def group_members(pgids: Sequence[int]) -> list[int]:
    """Processes (pids) still alive in these process groups (Linux /proc)."""
    wanted = set(pgids)
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid pgrp ...: comm may hold spaces; split after the last ')'
        fields = stat[stat.rfind(")") + 2 :].split()
        if len(fields) > 2 and fields[0] != "Z" and int(fields[2]) in wanted:
            out.append(int(entry.name))
    return out


__all__ = ["Child", "ChildFailed", "Supervisor", "group_members"]
