"""One writer per output folder: ``with RunLock(out): ...`` around everything ``lsw run`` writes there.

The lock is the file ``OUT/.lsw-run.lock``, created atomically with ``O_CREAT | O_EXCL`` (of two runs
starting at once exactly one creates it) and holding one JSON line: the owner's ``pid``, ``host``
(``socket.gethostname()``), ``started_utc``, the process start tick ``pid_start`` (field 22 of
``/proc/PID/stat`` where there is one: a pid reused by another process after a reboot or wrap-around is
not mistaken for the owner) and a random ``token``.

- Another live run holds it: :class:`RunLockedError` (a ``FileExistsError``, one line naming the folder,
  pid, host and start time).
- The lock file appears with its whole record at once (written to a temporary file, then hard-linked to
  its name, which fails if it exists), so no run reads a half-written lock of a live one.
- A stale lock (owner on this host no longer alive, or its pid now belongs to another process): a
  warning is logged and the lock is taken over. Take-over deletes the stale file under a breaker mutex
  (``.lsw-run.lock.break``, ``O_EXCL``) and only while it still holds the stale record, so of runs taking
  over at once exactly one wins; the others see the winner's fresh lock.
- A lock from another host cannot be checked from here: refused, with the hint to delete the file if
  that run is gone. An unreadable lock file younger than ``partial_grace_s`` (a run between creating and
  writing it) counts as held; an older one is stale.
- Released on exit of the ``with`` block, on success, on an exception and on Ctrl-C; only a lock that
  still carries this holder's token is removed. A lock that cannot be removed (the folder turned
  read-only) is logged, never raised over the error in flight: the next run finds it stale. A run killed by SIGKILL leaves its lock; the next run
  finds it stale.
"""
from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import secrets
import socket
import time
from pathlib import Path

log = logging.getLogger("lsw.io")

LOCK_NAME = ".lsw-run.lock"


class RunLockedError(FileExistsError):
    """The output folder is being written by another run."""


def _proc_start(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks since boot (Linux /proc), or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat[stat.rindex(")") + 2:].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host (signal 0; EPERM means it exists)."""
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


class RunLock:
    """Exclusive lock of ``folder`` for one writing run (see the module doc). ``create``: make the folder
    (and its parents) if missing. Use as a context manager, or ``acquire()`` / ``release()``."""

    def __init__(self, folder, *, create: bool = True, partial_grace_s: float = 10.0):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.create = create
        self.partial_grace_s = float(partial_grace_s)
        self.took_over: dict | None = None     # the stale owner's record when this lock replaced one
        self._token: str | None = None

    # ------------------------------------------------------------------------------------- owner records
    def _record(self) -> dict:
        pid = os.getpid()
        return {"pid": pid, "host": socket.gethostname(), "pid_start": _proc_start(pid), "token": self._token,
                "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}

    def read_owner(self) -> dict | None:
        """The record in the lock file, {} if it is unreadable / partial, None if there is no lock."""
        try:
            with open(self.path, "rb") as f:
                text = f.read(4096)
        except FileNotFoundError:
            return None
        try:
            rec = json.loads(text.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            return {}
        return rec if isinstance(rec, dict) else {}

    def _is_stale(self, rec: dict) -> tuple[bool, str]:
        """(stale?, why) for a lock record read from the file."""
        if not rec:
            try:
                age = time.time() - self.path.stat().st_mtime
            except FileNotFoundError:
                return True, "it vanished"
            if age < self.partial_grace_s:
                return False, "its lock file is being written"
            return True, f"its lock file is unreadable and {age:.0f} s old"
        pid, host = rec.get("pid"), rec.get("host")
        if host != socket.gethostname():
            return False, f"host {host!r} (cannot check from here; delete {self.path} if that run is gone)"
        if not pid_alive(pid):
            return True, f"pid {pid} is not running"
        start = rec.get("pid_start")
        if start is not None and _proc_start(pid) not in (None, start):
            return True, f"pid {pid} is now another process"
        return False, f"pid {pid} on {host}, started {rec.get('started_utc', '?')}"

    # ------------------------------------------------------------------------------------- acquire / release
    def acquire(self) -> "RunLock":
        if self._token is not None:
            raise RuntimeError(f"{self.path}: already held by this RunLock")
        if self.folder.exists() and not self.folder.is_dir():
            raise NotADirectoryError(f"{self.folder}: exists and is not a folder")
        if self.create:
            self.folder.mkdir(parents=True, exist_ok=True)
        elif not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: no such folder")
        self._token = token = secrets.token_hex(8)
        try:
            return self._acquire(token)
        except BaseException:
            self._token = None
            raise

    def _acquire(self, token: str) -> "RunLock":
        body = (json.dumps(self._record(), sort_keys=True) + "\n").encode("utf-8")
        for _ in range(200):
            try:
                if self._create(body, token):
                    return self
            except OSError as exc:
                raise OSError(exc.errno, f"{self.folder}: cannot create the run lock {LOCK_NAME} "
                                         f"({exc.strerror})") from None
            rec = self.read_owner()
            if rec is None:
                continue                  # released meanwhile: try again
            stale, why = self._is_stale(rec)
            if not stale:
                raise RunLockedError(f"{self.folder}: another lsw run is writing this folder ({why}); "
                                     f"wait for it or use another --out") from None
            if not self._break_stale(rec, why):
                time.sleep(0.01)          # another run is breaking it: see what it leaves
        raise RunLockedError(f"{self.folder}: could not take the run lock {LOCK_NAME} (other runs keep taking it)")

    def _create(self, body: bytes, token: str) -> bool:
        """Create the lock file with its whole record at once: written to a temporary file and hard-linked
        to the lock's name (fails if it exists), so no other run ever reads a half-written lock. Where
        hard links are not supported: ``O_CREAT | O_EXCL`` and a write. False if the lock exists."""
        tmp = self.path.with_name(f"{LOCK_NAME}.{os.getpid()}.{token}.tmp")
        try:
            with open(tmp, "xb") as f:
                f.write(body)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, self.path)
                return True
            except FileExistsError:
                return False
            except OSError:               # no hard links here (some network / FUSE file systems)
                pass
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(body)
                f.flush()
                os.fsync(f.fileno())
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            raise
        return True

    def _break_stale(self, rec: dict, why: str) -> bool:
        """Delete a stale lock under a breaker mutex (``LOCK.break``, made with ``O_EXCL``): of runs that
        found the same stale lock one deletes it, and only while the file still holds that record; the
        others wait and then see what the winner left. False when another run holds the mutex."""
        breaker = self.path.with_name(LOCK_NAME + ".break")
        try:
            os.close(os.open(breaker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        except FileExistsError:
            with contextlib.suppress(OSError):     # a breaker killed mid-way leaves it: old ones are removed
                if time.time() - breaker.stat().st_mtime > self.partial_grace_s:
                    os.unlink(breaker)
            return False
        try:
            if self.read_owner() != rec:
                return True                        # changed meanwhile: the next attempt decides
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(breaker)
        self.took_over = rec
        log.warning("%s: taking over a stale run lock (pid %s on %s, started %s: %s)", self.folder,
                    rec.get("pid", "?"), rec.get("host", "?"), rec.get("started_utc", "?"), why)
        return True

    def release(self) -> None:
        """Remove the lock if this holder still owns it (its token is in the file)."""
        if self._token is None:
            return
        token, self._token = self._token, None
        try:
            rec = self.read_owner()
        except OSError:
            rec = {}
        if rec and rec.get("token") == token:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            except OSError as exc:   # e.g. the folder turned read-only: never hide the error in flight
                log.warning("%s: cannot remove the run lock (%s); the next run will find it stale", self.path,
                            exc.strerror or exc)
        elif rec is not None:
            log.warning("%s: the run lock was replaced by another process; leaving it", self.path)

    @property
    def held(self) -> bool:
        return self._token is not None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> bool:
        self.release()
        return False
