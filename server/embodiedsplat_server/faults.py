"""Deterministic fault injection for the fault suite (``tests/service/test_faults.py``): a crash or a disk
error at an exact point of the frame log, snapshot and recovery code, instead of a kill raced against timing.

``EMBODIEDSPLAT_FAULT`` (read once, when the server process imports this module; unset: every hook is a
no-op) is a comma-separated list of rules:

- ``<point>:<n>`` - the process SIGKILLs itself the n-th time (counted from 1 since start) it reaches
  ``<point>``: a real ``kill -9``, nothing is flushed or cleaned up;
- ``<point>:<ERRNO>@<file>`` - every time it reaches ``<point>`` while ``<file>`` exists, the write fails with
  ``OSError(ERRNO)`` (``EROFS``, ``EIO``, ``ENOSPC``, ...): a read-only or failing disk that comes back when
  the file is removed (works as root, where permissions would not stop a write).

Points (see :data:`POINTS`): where the hook sits says what has and has not reached the disk at the crash.
"""

from __future__ import annotations

import errno as _errno
import os
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass

ENV = "EMBODIEDSPLAT_FAULT"
POINTS = {
    "log-write": "a log write: a segment created or a record appended (ERRNO form: the write fails)",
    "append-torn": "half of a frame's log record written, the rest not (a torn tail)",
    "append": "a frame's record written whole, the frame not applied yet",
    "applied": "a frame applied and its record written, its fsync and ack not done",
    "acked": "a frame applied and durable, its ack not sent yet",
    "fsync": "just before an fsync of the log records (group commit, --fsync always, a rewrite after a failed one)",
    "segment-open": "a new log segment created, half of its header written",
    "snapshot-write": "a snapshot's temp file written and fsynced, not renamed yet",
    "snapshot-durable": "a snapshot renamed and durable, the old snapshots and log segments not pruned yet",
    "prune": "one file (old snapshot or log segment) of a pruning deleted, the others not yet",
    "replay": "recovery at start: one more logged frame replayed",
    "recovery-fsync": "recovery at start: the fsync of a log segment before it is read",
}


@dataclass
class Rule:
    point: str
    nth: int = 0          # kill rule: the n-th hit
    errno: int = 0        # error rule: the errno raised while ``flag`` exists
    flag: str = ""
    hits: int = 0


class FaultPlan:
    """The parsed rules; :meth:`hit` is called at each point."""

    def __init__(self, spec: str = ""):
        self.rules: dict[str, list[Rule]] = {}
        self._lock = threading.Lock()
        for part in filter(None, (p.strip() for p in spec.split(","))):
            point, _, arg = part.partition(":")
            if point not in POINTS or not arg:
                raise ValueError(f"{ENV}: bad rule {part!r} (<point>:<n> or <point>:<ERRNO>@<file>; points: "
                                 f"{', '.join(POINTS)})")
            if "@" in arg:
                name, _, flag = arg.partition("@")
                code = getattr(_errno, name, None)
                if not isinstance(code, int) or not flag:
                    raise ValueError(f"{ENV}: bad rule {part!r}: {name!r} is not an errno name, or no file")
                rule = Rule(point, errno=code, flag=flag)
            else:
                if not arg.isdigit() or int(arg) < 1:
                    raise ValueError(f"{ENV}: bad rule {part!r}: the count must be a positive integer")
                rule = Rule(point, nth=int(arg))
            self.rules.setdefault(point, []).append(rule)

    def hit(self, point: str, before_kill: Callable[[], object] | None = None) -> None:
        """Reach ``point``: raise the rule's OSError while its file exists, or (the n-th time) run
        ``before_kill`` (the partial work a crash interrupts) and SIGKILL this process."""
        for rule in self.rules.get(point, ()):
            if rule.errno:
                if os.path.exists(rule.flag):
                    raise OSError(rule.errno, f"{os.strerror(rule.errno)} (injected by {ENV} at {point})")
                continue
            with self._lock:
                rule.hits += 1
                due = rule.hits == rule.nth
            if due:
                if before_kill is not None:
                    before_kill()
                os.kill(os.getpid(), signal.SIGKILL)


PLAN = FaultPlan(os.environ.get(ENV, ""))


def hit(point: str, before_kill: Callable[[], object] | None = None) -> None:
    """The hook: a dictionary lookup when no rule names ``point``."""
    if PLAN.rules:
        PLAN.hit(point, before_kill)
