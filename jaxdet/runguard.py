"""What keeps a training run's workdir sound: one run per workdir (a lock file) and stop signals that end a run
between two steps (SIGINT / SIGTERM), never inside one.

* :class:`WorkdirLock`: ``WORKDIR/run.lock`` holds the owner's pid, host and start time, created with
  ``O_CREAT | O_EXCL`` (atomic on a local or NFSv3+ file system). A second run on the same workdir is refused
  with :class:`WorkdirInUse` naming the owner. A lock whose process is gone (same host, pid not alive) is
  stale: it is taken over with a warning. A lock from another host cannot be checked and is refused; the
  message says which file to delete if that run is dead.
* :class:`StopSignals`: while active, SIGINT and SIGTERM raise :class:`TrainingInterrupted` at once (nothing
  is being written then), except inside :meth:`StopSignals.deferred`, where the first signal is only recorded
  (``requested``): the training loop polls it between steps, so the checkpoint it writes is exactly the state
  after the step it is named for. A second signal inside ``deferred`` stops at once too, unless a checkpoint
  is being written (:meth:`StopSignals.critical`): a half-written orbax checkpoint is never committed, but
  the finished one should not be lost to an impatient second Ctrl-C.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import threading
import time
import warnings

__all__ = ["WorkdirInUse", "WorkdirLock", "TrainingInterrupted", "StopSignals", "EXIT_CODES"]

LOCK_NAME = "run.lock"
# What a shell reports for a process ended by the signal: 128 + signal number.
EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}


class WorkdirInUse(RuntimeError):
    """Another live run holds the workdir's lock (``owner``: its lock record)."""

    def __init__(self, msg, owner):
        super().__init__(msg)
        self.owner = owner


class TrainingInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT / SIGTERM. ``signum``: the signal; ``checkpoint``: the step of the checkpoint that
    holds the state the run reached (None when nothing was trained or written)."""

    def __init__(self, msg, signum, checkpoint=None):
        super().__init__(msg)
        self.signum, self.checkpoint = signum, checkpoint


def _alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host (a zombie counts as alive until reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class WorkdirLock:
    """``with WorkdirLock(workdir):`` holds ``WORKDIR/run.lock`` for the block. Raises :class:`WorkdirInUse` when
    a live run holds it; warns (``UserWarning``) and takes it over when its owner is dead."""

    def __init__(self, workdir: str):
        self.path = os.path.join(os.path.abspath(workdir), LOCK_NAME)
        self.record = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
        self.held = False

    def _try_create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(self.record, f)
        return True

    def _owner(self) -> dict | None:
        """The lock's record; None when the file vanished meanwhile; ``{}`` when unreadable (a crash while it
        was being written)."""
        try:
            with open(self.path) as f:
                rec = json.load(f)
            return rec if isinstance(rec, dict) else {}
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {}

    def _young(self) -> bool:
        try:
            return time.time() - os.path.getmtime(self.path) < 2.0
        except OSError:
            return False

    def acquire(self) -> "WorkdirLock":
        for _ in range(5):  # another run may take over or release between our tries
            if self._try_create():
                self.held = True
                return self
            owner = self._owner()
            if owner is None:
                continue
            if not owner and self._young():  # being written by the run that just created it
                time.sleep(0.2)
                continue
            pid, host = owner.get("pid"), owner.get("host")
            if host == self.record["host"] and isinstance(pid, int) and (pid == os.getpid() or _alive(pid)):
                raise WorkdirInUse(f"{os.path.dirname(self.path)} is in use by another training run (pid {pid} on "
                                   f"{host}, lock {self.path}); wait for it to finish or use another --workdir",
                                   owner)
            if owner and host != self.record["host"]:
                raise WorkdirInUse(f"{os.path.dirname(self.path)} is in use by a training run on host {host} (pid "
                                   f"{pid}, lock {self.path}); if that run is dead, delete the lock file and rerun",
                                   owner)
            warnings.warn(f"{self.path}: taking over a stale lock of a run that is gone (pid {pid} on {host}); "
                          f"its last checkpoint is where this run resumes", stacklevel=2)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        raise WorkdirInUse(f"{self.path}: could not take the lock (other runs keep taking it)", {})

    def release(self) -> None:
        """Remove the lock if it is still ours (a run that took over a lock we lost keeps its own)."""
        if self.held and (self._owner() or {}).get("pid") == self.record["pid"]:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        self.held = False

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


class StopSignals:
    """SIGINT / SIGTERM handling for the duration of a ``with`` block (main thread only: elsewhere Python keeps
    its own handlers and this is inert). See the module docstring."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, log=print):
        self.log = log
        self.requested: int | None = None
        self._defer = self._critical = False
        self._old: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self._defer and (self.requested is None or self._critical):
            if self.requested is None:
                self.log(f"{name}: stopping after the step in flight and writing its checkpoint "
                         f"(send it again to stop at once without one)")
            self.requested = self.requested or signum
            return
        raise TrainingInterrupted(f"{name}: stopped at once; nothing new was written", signum)

    @contextlib.contextmanager
    def deferred(self):
        """Inside: the first signal is recorded in ``requested`` and acted on by the caller between steps."""
        self._defer = True
        try:
            yield self
        finally:
            self._defer = False

    @contextlib.contextmanager
    def critical(self):
        """Inside: every signal is only recorded (a checkpoint being written is finished first)."""
        old, self._critical = self._critical, True
        try:
            yield
        finally:
            self._critical = old
