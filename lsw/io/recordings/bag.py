"""The messages of one ROS bag — ROS 1 ``.bag`` (RealSense SDK files are ROS 1 bags), ROS 2 folder
(sqlite3 or MCAP storage) or a bare ``.mcap`` / ``.db3`` file — read with the pure-Python ``rosbags``
package (the optional extra ``lsw[ros]``, imported lazily).

:class:`BagSource` gives per topic the sorted log times [ns] (the time each message was recorded), the
k-th message's raw bytes on demand (random access through the bag's own index: the chunk holding it is
read, nothing else), a stream of chosen messages in file order (each chunk read once: memory
independent of the bag's length) and deserialisation with the types the bag itself declares.

A ROS 1 bag without its index — the recorder was killed (``.bag.active``) or the file was cut short —
is scanned once instead (:mod:`lsw.io.recordings.ros1_scan`): the messages before the damage are used,
and ``damage`` says where and what. Other unreadable files raise one ValueError naming the file.
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("lsw.io")

INSTALL_HINT = 'pip install "lsw[ros]"'


class MissingRosbagsError(ImportError, ValueError):
    """The optional extra lsw[ros] is not installed (a ValueError too: the CLI prints one line)."""


def require_rosbags(path, module: str = "rosbags.highlevel"):
    """Import ``module`` of rosbags, or raise MissingRosbagsError naming ``path`` and the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if exc.name is not None and not exc.name.startswith("rosbags"):
            raise
        raise MissingRosbagsError(f"{path}: reading ROS bags needs the optional ros extra (rosbags is not "
                                  f"installed): {INSTALL_HINT}") from None


@dataclass
class TopicInfo:
    """One topic: name, message type (ROS 2 spelling, e.g. ``sensor_msgs/msg/Image``), message count."""
    name: str
    msgtype: str
    count: int


def _is_damage(text: str) -> bool:
    text = text.lower()
    return any(w in text for w in ("not indexed", "index looks damaged", "could not be read", "got only",
                                   "header could not", "unexpected", "could not read"))


class BagSource:
    """Random and streamed access to the messages of one bag (see the module doc).

    ``path``: the bag file, ROS 2 bag folder or ``.mcap`` / ``.db3`` file; ``topics``: name -> TopicInfo;
    ``format``: "ros1" or "ros2"; ``damage``: None, or what stopped the scan of an unindexed ROS 1 bag.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.damage = None
        self._times: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()          # read() may be called from decoding threads
        self.format = "ros1" if self.path.suffix == ".bag" else "ros2"
        hl = require_rosbags(self.path)
        self._scan = self._reader = None
        try:
            self._reader = hl.AnyReader([self.path])
            self._reader.open()
            inner = self._reader.readers[0]
            if self.format == "ros1" and all(hasattr(inner, a) for a in ("indexes", "chunks", "path")):
                from lsw.io.recordings.ros1_scan import Ros1Scan
                self._scan = Ros1Scan.from_index(inner)   # the index rosbags read; data sliced, not copied
        except Exception as exc:   # rosbags raises its own error classes (AnyReaderError, ReaderError, ...)
            if isinstance(exc, (FileNotFoundError, PermissionError)):
                raise
            text = " ".join(str(a) for a in exc.args) or type(exc).__name__
            if self.format == "ros1" and _is_damage(text):
                from lsw.io.recordings.ros1_scan import Ros1Scan
                self._reader = None
                self._scan = Ros1Scan(self.path)
                self.damage = self._scan.damage or f"the bag has no index ({text})"
                log.warning("%s: %s; scanned the file: %d messages before the damage are used", self.path,
                            self.damage, self._scan.message_count)
            else:
                raise ValueError(f"{self.path}: cannot read the bag ({text})") from None
        conns = self._scan.connections if self._scan is not None else self._reader.connections
        self._conns: dict[str, list] = {}
        for c in conns:
            self._conns.setdefault(c.topic, []).append(c)
        self.topics = {t: TopicInfo(t, cs[0].msgtype, int(sum(c.msgcount for c in cs)))
                       for t, cs in sorted(self._conns.items())}

    # ---- index -------------------------------------------------------------------------------
    def times(self, topic: str) -> np.ndarray:
        """(N,) int64 sorted log times [ns] of the messages of ``topic`` (cached). From the bag's index
        (ROS 1), else from one pass over the topic's raw messages (no decoding)."""
        if topic not in self._times:
            self.index([topic])
        return self._times[topic]

    def index(self, topics) -> None:
        """Build the time index of several topics at once (one pass where a pass is needed)."""
        todo = [t for t in topics if t not in self._times]
        if not todo:
            return
        if self._scan is not None:
            for t in todo:
                self._times[t] = self._scan.times(self._conns[t])
            return
        times = self._sqlite_times(todo)
        if times is not None:
            self._times.update(times)
            return
        found = {t: [] for t in todo}
        for topic, stamp, _ in self.messages(todo):
            found[topic].append(stamp)
        for t, s in found.items():
            self._times[t] = np.array(s, dtype=np.int64)

    def _sqlite_times(self, topics):
        """{topic: sorted times} read from the ``messages`` table of every uncompressed sqlite3 file of a
        ROS 2 bag (timestamps only, no message data), or None for another storage."""
        import sqlite3
        storage = getattr(self._reader.readers[0], "storage", None)
        parts = getattr(storage, "storages", [storage])
        paths = [getattr(p, "path", None) for p in parts]
        if not paths or any(p is None or Path(p).suffix != ".db3" or not Path(p).is_file() for p in paths):
            return None
        if getattr(getattr(storage, "metadata", None), "compression_mode", None) == "file":
            return None
        found = {t: [] for t in topics}
        try:
            for p in paths:
                with contextlib.closing(sqlite3.connect(f"file:{p}?mode=ro", uri=True)) as db:
                    for t in topics:
                        found[t] += [r[0] for r in db.execute(
                            "SELECT messages.timestamp FROM messages JOIN topics ON topics.id = messages.topic_id "
                            "WHERE topics.name = ?", (t,))]
        except sqlite3.Error:
            return None
        return {t: np.sort(np.array(v, dtype=np.int64)) for t, v in found.items()}

    # ---- reading -----------------------------------------------------------------------------
    def messages(self, topics, start=None, stop=None):
        """Yield (topic, log time [ns], raw bytes) of ``topics`` in time order, [start, stop) if given."""
        conns = [c for t in topics for c in self._conns[t]]
        if self._scan is not None:    # ROS 1: read through the index (lsw.io.recordings.ros1_scan)
            yield from self._scan.messages(conns, start, stop)
            return
        for conn, stamp, raw in self._reader.messages(connections=conns, start=start, stop=stop):
            yield conn.topic, stamp, raw

    def read(self, topic: str, k: int) -> bytes:
        """The raw bytes of the k-th message (in time order) of ``topic``."""
        times = self.times(topic)
        t = int(times[k])
        rank = k - int(np.searchsorted(times, t, side="left"))
        with self._lock:
            for j, (_, _, raw) in enumerate(self.messages([topic], start=t, stop=t + 1)):
                if j == rank:
                    return raw
        raise ValueError(f"{self.path}: message {k} of {topic} could not be read")

    def stream(self, wanted: dict):
        """Yield (topic, k, raw) for the message positions ``wanted[topic]`` (a set of k) in file order,
        reading each chunk once."""
        counters = {t: 0 for t in wanted}
        last = {t: max(ks) if ks else -1 for t, ks in wanted.items()}
        active = [t for t in wanted if last[t] >= 0]
        if not active:
            return
        for topic, _, raw in self.messages(active):
            k = counters[topic]
            counters[topic] = k + 1
            if k in wanted[topic]:
                yield topic, k, raw
            if all(counters[t] > last[t] for t in active):
                return

    def first(self, topic: str):
        """The first message of ``topic``, deserialised (None if the topic has none)."""
        for _, _, raw in self.messages([topic]):
            return self.deserialize(raw, self.topics[topic].msgtype, topic)
        return None

    def all(self, topic: str):
        """Yield (log time [ns], message) of every message of ``topic``, deserialised."""
        msgtype = self.topics[topic].msgtype
        for _, stamp, raw in self.messages([topic]):
            yield stamp, self.deserialize(raw, msgtype, topic)

    def deserialize(self, raw: bytes, msgtype: str, topic: str = ""):
        """A message object from its raw bytes (ValueError naming the file and topic if it fails)."""
        try:
            if self._reader is not None:
                return self._reader.deserialize(raw, msgtype)
            return self._scan.deserialize(raw, msgtype)
        except Exception as exc:   # rosbags' SerdeError / AnyReaderError, struct errors on a cut message
            text = " ".join(str(a) for a in exc.args) or type(exc).__name__
            raise ValueError(f"{self.path}: {topic} message cannot be decoded as {msgtype} ({text})") from None

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        if self._scan is not None:
            self._scan.close()
            self._scan = None
