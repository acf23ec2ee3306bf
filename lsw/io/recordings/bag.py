"""The messages of one ROS bag — ROS 1 ``.bag`` (RealSense SDK files are ROS 1 bags), ROS 2 folder
(sqlite3 or MCAP storage) or a bare ``.mcap`` / ``.db3`` file — read with the pure-Python ``rosbags``
package (the optional extra ``lsw[ros]``, imported lazily).

:class:`BagSource` gives per topic the sorted log times [ns] (the time each message was recorded), their
header stamps (from the first bytes of each serialised message, nothing deserialised), the k-th
message's raw bytes on demand (random access through the bag's own index: the chunk holding it is read,
nothing else), a stream of chosen messages in file order (each chunk read once: memory independent of
the bag's length) and deserialisation with the types the bag itself declares.

Damaged bags give the messages before the damage, one warning naming the file and where it stopped,
and ``damage`` (what ``lsw inspect`` prints):

- a ROS 1 bag without its index (the recorder was killed: ``.bag.active``; the file was cut short) is
  scanned once (:mod:`lsw.io.recordings.ros1_scan`);
- an MCAP file rosbags cannot open (no summary or footer, a chunk cut mid-way) is scanned record by
  record (:mod:`lsw.io.recordings.mcap_scan`);
- a sqlite3 file shorter than its header says or ending inside a page (SQLite refuses it, or reads the
  missing bytes as zeros), or that SQLite finds malformed, is read row by row through a VFS that fails
  every read past the file's end (:mod:`lsw.io.recordings.sqlite_scan`);
- a ROS 2 folder whose ``metadata.yaml`` is missing, cut short or inconsistent is read from its storage
  files without it; a topic count in metadata.yaml unlike the storage's is corrected with a warning.

Other unreadable files raise one ValueError naming the file.
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lsw.io.recordings.messages import header_stamp_ns

log = logging.getLogger("lsw.io")

INSTALL_HINT = 'pip install "lsw[ros]"'
_WARNED: set = set()          # warnings given about damaged files (BagSource._warn)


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


_ROS2_DAMAGE = ("magic is invalid", "invalid mcap footer", "truncated record", "summary offset", "malformed",
                "disk i/o", "not a database", "size mismatch", "checksum mismatch", "unexpected record",
                "invalid message record", "invalid chunk record", "seems to be empty", "corrupt")
_METADATA_KEYS = ("version", "storage_identifier", "relative_file_paths", "topics_with_message_count",
                  "duration", "starting_time", "message_count")


def _blob_heads(db, rowids) -> list[bytes]:
    """The first 16 bytes of the data of the given ``messages`` rows (SQLite incremental blob I/O)."""
    heads = []
    for rowid in rowids:
        with db.blobopen("messages", "data", rowid, readonly=True) as blob:
            heads.append(blob.read(16))
    return heads


def storage_files(folder: Path) -> list[Path]:
    """The ROS 2 storage files (``.db3``, ``.mcap``) of a bag folder, in name order (split bags: _0, _1 ...)."""
    files = [p for p in folder.iterdir() if p.suffix in (".db3", ".mcap") and p.is_file()]
    return sorted(files, key=lambda p: (len(p.stem), p.stem))


def metadata_problem(folder: Path) -> str | None:
    """Why the ``metadata.yaml`` of a ROS 2 bag folder cannot be used (missing, unreadable, cut short,
    inconsistent counts), or None."""
    from lsw.config_support import read_yaml_file
    meta = folder / "metadata.yaml"
    if not meta.is_file():
        return "metadata.yaml is missing"
    try:
        info = read_yaml_file(meta)
    except ValueError as exc:
        return f"metadata.yaml is cut short or invalid ({str(exc).removeprefix(str(meta) + ': ')})"
    info = info.get("rosbag2_bagfile_information") if isinstance(info, dict) else None
    if not isinstance(info, dict):
        return "metadata.yaml holds no rosbag2_bagfile_information"
    missing = [k for k in _METADATA_KEYS if k not in info]
    if missing:
        return f"metadata.yaml is cut short or incomplete (no {', '.join(missing)})"
    topics = info["topics_with_message_count"]
    try:
        counted = sum(int(t["message_count"]) for t in topics)
        names = [t["topic_metadata"]["name"] for t in topics]
    except (TypeError, KeyError, ValueError):
        return "metadata.yaml is cut short or incomplete (a topic entry without its name or count)"
    if counted != info["message_count"] or len(set(names)) != len(names):
        return (f"metadata.yaml is inconsistent (its topics count {counted} messages, its message_count says "
                f"{info['message_count']})")
    return None


def _compression_mode(folder: Path) -> str:
    """The ``compression_mode`` metadata.yaml names ("" when it names none or cannot be read)."""
    from lsw.config_support import read_yaml_file
    try:
        info = read_yaml_file(folder / "metadata.yaml")["rosbag2_bagfile_information"]
        return str(info.get("compression_mode") or "").lower()
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return ""


def sqlite_cut_short(path: Path) -> bool:
    """Whether an SQLite file is shorter than its header declares or ends inside a page (SQLite itself
    may open such a file and read the missing part of its last page as zeros)."""
    from lsw.io.recordings.sqlite_scan import declared_size
    try:
        page, declared = declared_size(path)
    except ValueError:
        return True
    size = path.stat().st_size
    return size % page != 0 or size < declared


def scan_storage(path: Path, files: list[Path]):
    """The readable messages of ROS 2 storage files (McapScan / Sqlite3Scan; a ScanSet of several)."""
    from lsw.io.recordings.mcap_scan import McapScan
    from lsw.io.recordings.scan_index import ScanSet
    from lsw.io.recordings.sqlite_scan import Sqlite3Scan
    scans = []
    try:
        for f in files:
            scans.append(McapScan(f) if f.suffix == ".mcap" else Sqlite3Scan(f))
    except BaseException:
        for scan in scans:
            scan.close()
        raise
    return scans[0] if len(scans) == 1 else ScanSet(path, scans)


class BagSource:
    """Random and streamed access to the messages of one bag (see the module doc).

    ``path``: the bag file, ROS 2 bag folder or ``.mcap`` / ``.db3`` file; ``topics``: name -> TopicInfo;
    ``format``: "ros1" or "ros2"; ``damage``: None, or what is damaged (where the scan of a bag without
    a usable index stopped; a ROS 2 folder's unusable metadata.yaml).
    """

    def __init__(self, path):
        self.path = Path(path)
        self.damage = None
        self._times: dict[str, np.ndarray] = {}
        self._stamps: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()          # read() may be called from decoding threads
        self.format = "ros1" if self.path.suffix == ".bag" else "ros2"
        hl = require_rosbags(self.path)
        self._scan = self._reader = None
        if self.format == "ros1":
            self._open_ros1(hl)
        else:
            self._open_ros2(hl)
        conns = self._scan.connections if self._scan is not None else self._reader.connections
        self._conns: dict[str, list] = {}
        for c in conns:
            self._conns.setdefault(c.topic, []).append(c)
        self.topics = {t: TopicInfo(t, cs[0].msgtype, int(sum(c.msgcount for c in cs)))
                       for t, cs in sorted(self._conns.items())}

    def _warn(self, fmt: str, *args) -> None:
        """log.warning, once per process for the same message about the same unchanged file (``lsw
        inspect`` opens a bag twice)."""
        try:
            st = self.path.stat()
            key = (fmt % args, st.st_size, st.st_mtime_ns)
        except OSError:
            key = (fmt % args,)
        if key not in _WARNED:
            _WARNED.add(key)
            log.warning(fmt, *args)

    def _open_ros1(self, hl) -> None:
        from lsw.io.recordings.ros1_scan import Ros1Scan
        try:
            self._reader = hl.AnyReader([self.path])
            self._reader.open()
            inner = self._reader.readers[0]
            if all(hasattr(inner, a) for a in ("indexes", "chunks", "path")):
                self._scan = Ros1Scan.from_index(inner)   # the index rosbags read; data sliced, not copied
        except Exception as exc:   # rosbags raises its own error classes (AnyReaderError, ReaderError, ...)
            if isinstance(exc, (FileNotFoundError, PermissionError)):
                raise
            text = " ".join(str(a) for a in exc.args) or type(exc).__name__
            if not _is_damage(text):
                raise ValueError(f"{self.path}: cannot read the bag ({text})") from None
            self._reader = None
            self._scan = Ros1Scan(self.path)
            self.damage = self._scan.damage or f"the bag has no index ({text})"
            self._warn("%s: %s; scanned the file: %d messages before the damage are used", self.path,
                        self.damage, self._scan.message_count)

    def _open_ros2(self, hl) -> None:
        """rosbags' reader; a folder with an unusable metadata.yaml: its storage files without it; a
        storage file rosbags finds damaged: scanned (McapScan, Sqlite3Scan)."""
        paths = [self.path]
        if self.path.is_dir():
            problem = metadata_problem(self.path)
            if problem is not None:
                paths = storage_files(self.path)
                if not paths:
                    raise ValueError(f"{self.path}: {problem}, and the folder holds no .db3 / .mcap storage file")
                self.damage = f"{problem}; read {', '.join(p.name for p in paths)} without it"
                self._warn("%s: %s", self.path, self.damage)
        files = storage_files(self.path) if self.path.is_dir() and paths == [self.path] else paths
        short = next((f.name for f in files if f.suffix == ".db3" and sqlite_cut_short(f)), None)
        text = f"{short} is shorter than its header says" if short else None
        if short is None:
            try:
                self._reader = hl.AnyReader(paths)
                self._reader.open()
                return
            except Exception as exc:   # rosbags raises its own error classes (AnyReaderError, ReaderError, ...)
                if isinstance(exc, (FileNotFoundError, PermissionError)):
                    raise
                text = " ".join(str(a) for a in exc.args) or type(exc).__name__
                if not any(w in text.lower() for w in _ROS2_DAMAGE):
                    raise ValueError(f"{self.path}: cannot read the bag ({text})") from None
        self._reader = None
        if self.path.is_dir() and _compression_mode(self.path) not in ("", "none"):
            raise ValueError(f"{self.path}: cannot read the bag ({text}); its messages are compressed one by one "
                             f"(compression_mode {_compression_mode(self.path)}), which lsw cannot salvage")
        self._scan = scan_storage(self.path, files)
        where = self._scan.damage or f"rosbags cannot open it ({text})"
        self.damage = f"{self.damage}; {where}" if self.damage else where
        self._warn("%s: %s; scanned the storage: %d messages before the damage are used", self.path,
                    where, self._scan.message_count)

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
        if times is None:            # one pass over the raw messages: log times, and header stamps with them
            found, heads = {t: [] for t in todo}, {t: [] for t in todo}
            for topic, stamp, raw in self.messages(todo):
                found[topic].append(stamp)
                heads[topic].append(bytes(raw[:16]))
            times = {t: np.array(s, dtype=np.int64) for t, s in found.items()}
            self._set_stamps(heads)
        self._times.update(times)
        for t, ts in times.items():
            if len(ts) != self.topics[t].count:      # metadata.yaml's count, not the storage's
                self._warn("%s: metadata.yaml counts %d messages of %s, the storage holds %d: the storage's are "
                            "used", self.path, self.topics[t].count, t, len(ts))
                self.topics[t].count = len(ts)

    def header_stamps(self, topics) -> dict:
        """{topic: (N,) int64 header stamps [ns] of its messages in log-time order (the order of
        ``times``); 0 where a message's first bytes hold no valid stamp}: read from the first bytes of each
        serialised message (a std_msgs/Header leads it), nothing deserialised; cached."""
        todo = [t for t in topics if t not in self._stamps]
        if todo:
            found = self._sqlite_column(todo, "head")
            if found is None and self._scan is not None:
                found = self._scan.heads([c for t in todo for c in self._conns[t]])
            if found is None:
                found = {t: [] for t in todo}
                for topic, _, raw in self.messages(todo):
                    found[topic].append(raw[:16])
            self._set_stamps(found)
        return {t: self._stamps[t] for t in topics}

    def _set_stamps(self, heads: dict) -> None:
        ros1 = self.format == "ros1"
        for t, hs in heads.items():
            self._stamps[t] = np.array([header_stamp_ns(h, ros1) for h in hs], dtype=np.int64)

    def _sqlite_times(self, topics):
        """{topic: sorted times} from the ``messages`` table (see ``_sqlite_column``), or None."""
        found = self._sqlite_column(topics, "timestamp")
        return None if found is None else {t: np.sort(np.array(v, dtype=np.int64)) for t, v in found.items()}

    def _sqlite_column(self, topics, what: str):
        """{topic: [the timestamp, or the first 16 data bytes ("head"), of each message in time order]}
        read from the ``messages`` table of every uncompressed sqlite3 file of a ROS 2 bag that rosbags
        reads (heads through SQLite's incremental blob reads: the rest of the data is not read), or None
        for another storage."""
        import sqlite3
        if self._reader is None or len(self._reader.readers) != 1:
            return None
        storage = getattr(self._reader.readers[0], "storage", None)
        parts = getattr(storage, "storages", [storage])
        paths = [getattr(p, "path", None) for p in parts]
        if not paths or any(p is None or Path(p).suffix != ".db3" or not Path(p).is_file() for p in paths):
            return None
        if getattr(getattr(storage, "metadata", None), "compression_mode", None) in ("file", "message"):
            return None
        column = {"timestamp": "messages.timestamp", "head": "messages.id"}[what]
        found = {t: [] for t in topics}
        try:
            for p in paths:
                with contextlib.closing(sqlite3.connect(f"file:{p}?mode=ro", uri=True)) as db:
                    if what == "head" and not hasattr(db, "blobopen"):       # Python 3.10
                        column = "substr(messages.data, 1, 16)"
                    for t in topics:
                        values = [r[0] for r in db.execute(
                            f"SELECT {column} FROM messages JOIN topics ON topics.id = messages.topic_id "
                            "WHERE topics.name = ? ORDER BY messages.timestamp, messages.id", (t,))]
                        found[t] += _blob_heads(db, values) if column == "messages.id" else values
        except sqlite3.Error:
            return None
        return found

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
