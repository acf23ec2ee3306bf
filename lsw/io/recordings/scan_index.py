"""What the readers of damaged bags share (:mod:`~lsw.io.recordings.ros1_scan`,
:mod:`~lsw.io.recordings.mcap_scan`, :mod:`~lsw.io.recordings.sqlite_scan`): the connections found, an
index of the messages that can be read and deserialisation with the types the bag itself declares.

The index is one (N, 5) int64 array of rows ``(log time [ns], file, a, b, connection id)``, sorted (time
first, then file order); ``a, b`` say where the message is in ``file`` (a chunk position and an offset
in it, or a row id) and mean what the scanner that wrote them says. Connection ids are lsw's own, one
per (topic, type) over every file of a split bag.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class CutShort(Exception):
    """A record that is cut short or does not parse (where a scan stops)."""


@dataclass
class ScanConnection:
    """One connection of a scanned bag (the fields BagSource uses of a rosbags Connection).
    ``msgdef_format``: "msg" (ROS 1 / ROS 2 ``.msg`` text), "idl" or "" (none stored)."""
    id: int
    topic: str
    msgtype: str
    msgdef: str
    msgcount: int = 0
    owner: object = None
    msgdef_format: str = "msg"


def bag_types(conns, ros2: bool):
    """A rosbags Typestore holding the types the connections declare (ROS 2 types a bag does not
    declare: those of rosbags' latest ROS 2 store)."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
    types = {}
    for c in conns:
        if not c.msgdef:
            continue
        if c.msgdef_format == "idl":
            sep = "=" * 80 + "\n"
            parts = [p.split("\n", 1)[1] for p in c.msgdef.split(sep)[1:]] if c.msgdef.startswith(f"{sep}IDL: ") \
                else [c.msgdef]
            for idl in parts:
                types.update(get_types_from_idl(idl))
        else:
            types.update(get_types_from_msg(c.msgdef, c.msgtype))
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    if ros2 and any(c.msgtype not in store.fielddefs for c in conns):
        latest = get_typestore(Stores.LATEST).fielddefs
        store.register({k: v for k, v in latest.items() if k not in store.fielddefs})
    return store


class ScannedMessages:
    """The index of a scanned bag (module doc). Subclasses fill ``_conns`` through :meth:`_connection`,
    call :meth:`_finish` with the rows and implement ``_raw(file, a, b) -> bytes`` and ``close()``.

    ``connections`` (ScanConnection), ``message_count``, ``damage`` (None or a line), ``path``."""

    ros2 = True

    def _start(self, path) -> None:
        self.path, self.damage = path, None
        self._conns: dict[int, ScanConnection] = {}
        self._by_name: dict[tuple, int] = {}
        self._typestore = None

    def _connection(self, topic: str, msgtype: str, msgdef: str, fmt: str = "msg") -> int:
        """lsw's id of the connection (topic, msgtype), made on first sight."""
        key = (topic, msgtype)
        if key not in self._by_name:
            cid = len(self._by_name) + 1
            self._by_name[key] = cid
            self._conns[cid] = ScanConnection(cid, topic, msgtype, msgdef, msgdef_format=fmt)
        elif msgdef and not self._conns[self._by_name[key]].msgdef:
            self._conns[self._by_name[key]].msgdef, self._conns[self._by_name[key]].msgdef_format = msgdef, fmt
        return self._by_name[key]

    def _finish(self, rows) -> None:
        self._rows = np.array(rows, dtype=np.int64).reshape(-1, 5)
        self._rows = self._rows[np.lexsort(self._rows.T[::-1])] if len(self._rows) else self._rows
        for c in self._conns.values():
            c.msgcount = int(np.count_nonzero(self._rows[:, 4] == c.id))
        self.connections = list(self._conns.values())
        self.message_count = len(self._rows)

    def _select(self, conns, start=None, stop=None) -> np.ndarray:
        ids = np.array([c.id for c in conns], dtype=np.int64)
        rows = self._rows[np.isin(self._rows[:, 4], ids)]
        if start is not None:
            rows = rows[rows[:, 0] >= start]
        if stop is not None:
            rows = rows[rows[:, 0] < stop]
        return rows

    def times(self, conns) -> np.ndarray:
        """(N,) int64 sorted log times [ns] of the messages of the given connections."""
        return np.sort(self._select(conns)[:, 0])

    def messages(self, conns, start=None, stop=None):
        """Yield (topic, log time [ns], raw bytes) of the given connections in time order, [start, stop)."""
        for t, f, a, b, cid in self._select(conns, start, stop).tolist():
            yield self._conns[cid].topic, t, self._raw(f, a, b)

    def heads(self, conns) -> dict:
        """{topic: [the first 16 bytes of each message in time order]} of the given connections."""
        found = {c.topic: [] for c in conns}
        for t, f, a, b, cid in self._select(conns).tolist():
            found[self._conns[cid].topic].append(bytes(self._head(f, a, b)))
        return found

    def _head(self, file: int, a: int, b: int):
        """At least the first 16 bytes of a message (subclasses read less than the whole message)."""
        return self._raw(file, a, b)[:16]

    def deserialize(self, raw, msgtype: str):
        if self._typestore is None:
            self._typestore = bag_types(self._conns.values(), self.ros2)
        if self.ros2:
            return self._typestore.deserialize_cdr(bytes(raw), msgtype)
        return self._typestore.deserialize_ros1(raw, msgtype)


class ScanSet(ScannedMessages):
    """The files of a split ROS 2 bag, each scanned (a list of ScannedMessages), as one: connections
    merged by (topic, type), rows' ``file`` the position of the file in the list; ``damage`` the first
    file's that has one (the files after a damaged one are still read)."""

    def __init__(self, path, scans):
        self._start(path)
        self._scans = scans
        rows = []
        for f, scan in enumerate(scans):
            ids = {c.id: self._connection(c.topic, c.msgtype, c.msgdef, c.msgdef_format) for c in scan.connections}
            part = scan._rows.copy()
            part[:, 1] = f
            part[:, 4] = [ids[c] for c in part[:, 4].tolist()]
            rows.append(part)
            if self.damage is None and scan.damage:
                self.damage = f"{scan.path.name}: {scan.damage}"
        self._finish(np.concatenate(rows) if rows else [])

    def _raw(self, file: int, a: int, b: int):
        return self._scans[file]._raw(0, a, b)

    def _head(self, file: int, a: int, b: int):
        return self._scans[file]._head(0, a, b)

    def close(self) -> None:
        for scan in self._scans:
            scan.close()
