"""Atomic file writes: write a temporary file in the target's folder, fsync, then ``os.replace``.

On any error the temporary file is removed and an existing file at the target is left untouched
(byte for byte: it is never opened for writing). A failing write of the file system — a full disk
(ENOSPC, EDQUOT), a read-only or permission-denied folder (EROFS, EACCES, EPERM), an I/O error —
is raised as the same ``OSError`` subclass with one line naming the target and what went wrong, e.g.
``[Errno 28] cannot write out/checkpoint.pkl: No space left on device (out/checkpoint.pkl is unchanged)``.
Every file lsw writes goes through here (trajectories, PLY, metrics, config, report, figures,
checkpoints, g2o, synthetic sequences).
"""
from __future__ import annotations

import contextlib
import errno as _errno
import os
import tempfile
from pathlib import Path

# errors of the file system while writing (an OSError with another errno raised by the caller's own
# code inside the ``with`` block, e.g. reading some other file, is passed on unchanged)
WRITE_ERRNOS = frozenset({_errno.ENOSPC, _errno.EDQUOT, _errno.EROFS, _errno.EACCES, _errno.EPERM, _errno.EIO,
                          _errno.EFBIG})


def _write_error(exc: OSError, path: Path, existed: bool) -> OSError:
    kept = f"{path} is unchanged" if existed else "nothing was written"
    msg = f"cannot write {path}: {exc.strerror or exc} ({kept})"
    try:
        return type(exc)(exc.errno, msg) if exc.errno else type(exc)(msg)
    except TypeError:       # an OSError subclass with another constructor
        return OSError(exc.errno, msg)


@contextlib.contextmanager
def atomic_open(path, mode: str = "w", encoding: str | None = "utf-8", newline: str | None = "\n"):
    """Context manager yielding a file object (mode "w" text or "wb" binary) that replaces
    ``path`` only when the block exits without an exception."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"{path}: folder {folder} does not exist")
    existed = path.exists()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise _write_error(exc, path, existed) from None
    in_body = False
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        if mode == "wb":
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding, newline=newline)
        with f:
            in_body = True
            yield f
            in_body = False
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and (not in_body or exc.errno in WRITE_ERRNOS):
            raise _write_error(exc, path, existed) from None
        raise
    _fsync_dir(folder)


def _fsync_dir(folder: Path) -> None:
    """Make the rename durable (best effort: not every file system / OS lets a folder be fsynced)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


class HashingWriter:
    """File-like ``write`` passing bytes on to ``f`` while counting them (``size``) and hashing them
    (``sha256``, a hashlib object): a stream written once, its size and digest known at the end."""

    def __init__(self, f):
        import hashlib
        self._f = f
        self.sha256 = hashlib.sha256()
        self.size = 0

    def write(self, data) -> int:
        self.sha256.update(data)
        self.size += memoryview(data).nbytes
        return self._f.write(data)


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the Path."""
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the Path."""
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)
