"""A ROS 2 sqlite3 file (``.db3``) that is cut short, read row by row up to the damage.

SQLite refuses a database file shorter than its header says ("database disk image is malformed") and,
told to go on, would read the missing pages as zeros. :class:`Sqlite3Scan` opens the file through a
read-only SQLite VFS (``apsw``, installed with rosbags) that reports the size the header declares and
fails every read of a page that is not in the file, so a query either returns bytes that are in the
file or stops with an error — never zeros in place of data. It reads the ``topics`` (and, where
present, ``message_definitions``) table, then the ``messages`` rows in the order they were written,
each with its whole data, until the first row that cannot be read; those messages are used and
``damage`` says where the reading stopped. Index rows (:mod:`~lsw.io.recordings.scan_index`): ``a`` the
row id, ``b`` 0; a message is read again by its row id.
"""
from __future__ import annotations

import itertools
import struct
from pathlib import Path

from lsw.io.recordings.scan_index import ScannedMessages

_VFS_IDS = itertools.count()


def declared_size(path: Path) -> tuple[int, int]:
    """(page size, size the header declares [bytes]) of an SQLite file; ValueError if it is none."""
    with path.open("rb") as f:
        head = f.read(100)
    if len(head) < 100 or not head.startswith(b"SQLite format 3\x00"):
        raise ValueError(f"{path}: not an SQLite database (its 100-byte header is missing or cut short)")
    (page,) = struct.unpack(">H", head[16:18])
    page = 65536 if page == 1 else page
    (pages,) = struct.unpack(">I", head[28:32])
    return page, page * pages


def _strict_vfs(path: Path, declared: int):
    """An apsw VFS named uniquely that reads ``path`` only (see the module doc)."""
    import apsw
    size = path.stat().st_size

    class StrictFile(apsw.VFSFile):
        def __init__(self):            # noqa: D401 - apsw's file protocol, implemented in Python
            self._f = path.open("rb")

        def xRead(self, amount, offset):
            if offset + amount > size:
                raise apsw.IOError(f"page at byte {offset} is past the end of the file ({size} bytes)")
            self._f.seek(offset)
            return self._f.read(amount)

        def xFileSize(self):
            return max(size, declared)

        def xClose(self):
            self._f.close()

        def xDeviceCharacteristics(self):
            return 0

        def xSectorSize(self):
            return 0

        def xFileControl(self, op, ptr):
            return False

        def xCheckReservedLock(self):
            return False

        def xLock(self, level):
            return None

        def xUnlock(self, level):
            return None

    class StrictVFS(apsw.VFS):
        def xOpen(self, name, flags):
            return StrictFile()

    name = f"lsw-strict-{next(_VFS_IDS)}"
    return name, StrictVFS(name, "")


class Sqlite3Scan(ScannedMessages):
    """The readable messages of a ``.db3`` file (module doc): ``connections``, ``message_count``, ``damage``."""

    def __init__(self, path):
        import apsw
        self._start(Path(path))
        _, declared = declared_size(self.path)
        vfs_name, self._vfs = _strict_vfs(self.path, declared)
        self._db = None
        try:
            self._db = apsw.Connection(f"file:{self.path}?immutable=1", vfs=vfs_name,
                                       flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
            ids = self._topics()
        except apsw.Error as exc:
            self.close()
            raise ValueError(f"{self.path}: cannot read the bag's topics table ({exc})") from None
        except BaseException:
            self.close()
            raise
        rows = []
        try:
            for rowid, topic_id, stamp, _ in self._db.execute(
                    "SELECT id, topic_id, timestamp, data FROM messages ORDER BY id"):
                if topic_id in ids:
                    rows.append((stamp, 0, rowid, 0, ids[topic_id]))
        except apsw.Error as exc:
            last = f" after message row {rows[-1][2]}" if rows else ""
            self.damage = f"the file is damaged or cut short (reading stopped{last}: {exc})"
        self._finish(rows)

    def _topics(self) -> dict[int, int]:
        """{topics.id: lsw connection id} from the topics and message_definitions tables."""
        tables = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"topics", "messages"} <= tables:
            raise ValueError(f"{self.path}: no topics / messages table (not a ROS 2 bag)")
        defs = {}
        if "message_definitions" in tables:
            for name, encoding, text in self._db.execute(
                    "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"):
                defs[name] = (text, "idl" if "idl" in encoding else "msg")
        ids = {}
        for tid, name, msgtype, fmt in self._db.execute("SELECT id, name, type, serialization_format FROM topics"):
            if fmt != "cdr":
                raise ValueError(f"{self.path}: topic {name} has serialization format {fmt!r} (ROS 2 bags are cdr)")
            text, kind = defs.get(msgtype, ("", ""))
            ids[tid] = self._connection(name, msgtype, text, kind)
        return ids

    def _raw(self, file: int, rowid: int, _):
        row = self._db.execute("SELECT data FROM messages WHERE id = ?", (rowid,)).fetchone()
        return row[0]

    def _head(self, file: int, rowid: int, _):
        """The first 16 bytes of a message (SQLite incremental blob I/O: the rest is not read)."""
        blob = self._db.blob_open("main", "messages", "data", rowid, False)
        try:
            return blob.read(16)
        finally:
            blob.close()

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
        if self._vfs is not None:
            self._vfs.unregister()
            self._vfs = None
