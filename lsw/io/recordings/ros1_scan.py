"""A ROS 1 bag without a usable index, read by scanning its records from the start.

A bag whose recorder was killed (``rosbag record`` writes the index only on close: ``index_pos`` is 0)
or a file cut short (the index at its end is gone) cannot be opened by rosbags ("Bag is not indexed").
:class:`Ros1Scan` walks the records (bag format 2.0: ``u32 header_len, header fields name=value,
u32 data_len, data``): connection records, and chunks (none / bz2 / lz4) whose message records it
indexes by (time, chunk position, offset). The walk stops at the first record that does not parse or is
cut short (of an uncompressed chunk cut short, the messages that are whole); the messages before it
are used and ``damage`` says where it stopped. The scan keeps only
the index (one chunk is in memory at a time); reading a message afterwards reads its chunk again.

Every declared length is checked against the file size before anything is allocated.
"""
from __future__ import annotations

import bz2
import struct
from pathlib import Path

from lsw.io.recordings.scan_index import CutShort as _Cut
from lsw.io.recordings.scan_index import ScannedMessages

OP_MSG, OP_BAG_HEADER, OP_INDEX, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
_MAX_HEADER = 1 << 20          # a record header is a few hundred bytes; refuse absurd declared sizes


def _fields(buf: bytes) -> dict:
    out, i = {}, 0
    while i < len(buf):
        if i + 4 > len(buf):
            raise _Cut("header field length cut short")
        (n,) = struct.unpack_from("<I", buf, i)
        i += 4
        if n > len(buf) - i:
            raise _Cut("header field longer than its header")
        name, sep, value = buf[i:i + n].partition(b"=")
        if not sep:
            raise _Cut("header field without '='")
        out[name.decode("latin-1")] = value
        i += n
    return out


def _record(buf, pos: int, end: int):
    """(fields, data_start, data_len, next_pos) of the record at ``pos`` of ``buf`` (bytes or mmap-like)."""
    if pos + 4 > end:
        raise _Cut(f"record header cut short at byte {pos}")
    (hlen,) = struct.unpack_from("<I", buf, pos)
    if hlen > _MAX_HEADER or pos + 8 + hlen > end:
        raise _Cut(f"record at byte {pos} is cut short (header of {hlen} bytes)")
    fields = _fields(bytes(buf[pos + 4:pos + 4 + hlen]))
    (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
    start = pos + 8 + hlen
    if start + dlen > end:
        raise _Cut(f"record at byte {pos} is cut short ({dlen} data bytes declared, {end - start} left)")
    if "op" not in fields or len(fields["op"]) != 1:
        raise _Cut(f"record at byte {pos} has no op field")
    return fields, start, dlen, start + dlen


def _u32(fields, name) -> int:
    v = fields.get(name, b"")
    if len(v) != 4:
        raise _Cut(f"field {name} is not a uint32")
    return struct.unpack("<I", v)[0]


def _time(fields) -> int:
    v = fields.get("time", b"")
    if len(v) != 8:
        raise _Cut("message time is not 8 bytes")
    sec, nsec = struct.unpack("<II", v)
    return sec * 1_000_000_000 + nsec


def _uncompressed_marker():
    """rosbags' decompressor of uncompressed ROS 1 chunks (to read them in place), or None."""
    try:
        from rosbags.rosbag1.reader import decompressors
    except ImportError:
        return None
    return decompressors.get("none")


def _decompress(kind: bytes, data: bytes, size: int) -> bytes:
    if kind == b"none":
        return data
    if kind == b"bz2":
        out = bz2.decompress(data)
    elif kind == b"lz4":
        from lz4.frame import decompress    # installed with rosbags
        out = decompress(data)
    else:
        raise _Cut(f"unknown chunk compression {kind.decode('latin-1')!r}")
    if len(out) != size:
        raise _Cut(f"chunk decompresses to {len(out)} bytes, {size} declared")
    return out


class Ros1Scan(ScannedMessages):
    """The scanned bag: ``connections`` (ScanConnection), ``message_count``, ``damage`` (None or a line).
    Index rows (:mod:`~lsw.io.recordings.scan_index`): ``a`` the chunk's data position, ``b`` the
    message record's offset in the uncompressed chunk."""

    ros2 = False

    def __init__(self, path):
        self._start(Path(path))
        self._f = self.path.open("rb")
        self._size = self.path.stat().st_size
        self._ids: dict[int, int] = {}        # the bag's connection id -> lsw's
        self._chunks: dict[int, tuple] = {}   # chunk key -> (compression, data_len, size, data position)
        self._cache = (-1, b"")
        rows = []                                    # (time, 0, chunk position, offset in chunk, bag conn)
        magic = self._f.readline()
        if not magic.startswith(b"#ROSBAG V2.0"):
            self._f.close()
            raise ValueError(f"{self.path}: not a ROS 1 bag (version 2.0 magic line missing)")
        try:
            self._walk(self._f.tell(), rows)
        except (_Cut, struct.error, OSError, ValueError) as exc:
            self.damage = f"the file is damaged or cut short ({exc})"
        self._finish([(t, f, a, b, self._ids[c]) for t, f, a, b, c in rows if c in self._ids])

    @classmethod
    def from_index(cls, reader) -> "Ros1Scan":
        """The messages of an indexed bag that rosbags' ROS 1 ``reader`` (open) has read the index of:
        the same reading path without a scan (the message data are sliced from the chunk, not copied)."""
        self = cls.__new__(cls)
        self._start(Path(reader.path))
        self._f = self.path.open("rb")
        self._size = self.path.stat().st_size
        self._cache = (-1, b"")
        self._ids = {c.id: self._connection(c.topic, c.msgtype, c.msgdef.data) for c in reader.connections}
        none = _uncompressed_marker()
        self._chunks = {pos: (b"none", ch.datasize, ch.datasize, ch.datapos) if ch.decompressor is none else
                        (ch.decompressor, ch.datasize, None, ch.datapos) for pos, ch in reader.chunks.items()}
        self._finish([(e.time, 0, e.chunk_pos, e.offset, self._ids[cid])
                      for cid, entries in reader.indexes.items() for e in entries])
        return self

    def _walk(self, pos: int, rows: list) -> None:
        while pos < self._size:
            fields, start, dlen, missing = self._file_record(pos)
            op = fields["op"][0]
            if missing and op == OP_CHUNK and fields.get("compression", b"none") == b"none":
                self._chunks[start] = (b"none", dlen - missing, dlen - missing, start)   # the part that is there
                try:
                    self._index_chunk(start, rows)     # its whole records; the cut one ends the walk below
                except _Cut:
                    pass
            if missing:
                raise _Cut(f"record at byte {pos} is cut short ({dlen} data bytes declared, {dlen - missing} left)")
            if op == OP_CONNECTION:
                self._f.seek(start)
                self._add_connection(fields, self._f.read(dlen))
            elif op == OP_CHUNK:
                self._chunks[start] = (fields.get("compression", b"none"), dlen, _u32(fields, "size"), start)
                self._index_chunk(start, rows)
            pos = start + dlen

    def _file_record(self, pos: int):
        """(fields, data position, data length, bytes of the data missing at the end of the file) of the
        record at file position ``pos``; its data is not read."""
        self._f.seek(pos)
        head = self._f.read(4)
        if len(head) < 4:
            raise _Cut(f"record header cut short at byte {pos}")
        (hlen,) = struct.unpack("<I", head)
        if hlen > _MAX_HEADER or pos + 8 + hlen > self._size:
            raise _Cut(f"record at byte {pos} is cut short (header of {hlen} bytes)")
        body = self._f.read(hlen + 4)
        fields = _fields(body[:hlen])
        (dlen,) = struct.unpack_from("<I", body, hlen)
        start = pos + 8 + hlen
        if "op" not in fields or len(fields["op"]) != 1:
            raise _Cut(f"record at byte {pos} has no op field")
        return fields, start, dlen, max(0, start + dlen - self._size)

    def _index_chunk(self, chunk_pos: int, rows: list) -> None:
        data = self._chunk(chunk_pos)
        pos = 0
        while pos < len(data):
            fields, start, dlen, nxt = _record(data, pos, len(data))
            op = fields["op"][0]
            if op == OP_CONNECTION:
                self._add_connection(fields, data[start:start + dlen])
            elif op == OP_MSG:
                rows.append((_time(fields), 0, chunk_pos, pos, _u32(fields, "conn")))
            pos = nxt

    def _add_connection(self, fields: dict, data: bytes) -> None:
        from rosbags.typesys.msg import normalize_msgtype
        cid = _u32(fields, "conn")
        if cid in self._ids:
            return
        info = _fields(data)
        topic = fields.get("topic", b"").decode("utf-8", "replace")
        msgtype = normalize_msgtype(info.get("type", b"").decode("utf-8", "replace"))
        self._ids[cid] = self._connection(topic, msgtype, info.get("message_definition", b"").decode("utf-8"))

    def _chunk(self, chunk_pos: int) -> bytes:
        if self._cache[0] == chunk_pos:
            return self._cache[1]
        kind, dlen, size, datapos = self._chunks[chunk_pos]
        self._f.seek(datapos)
        if callable(kind):                 # an indexed bag: rosbags' decompressor of the chunk
            data = kind(self._f.read(dlen))
        else:
            if size > 64 * max(dlen, 1) + (1 << 20):
                raise _Cut(f"chunk at byte {chunk_pos} declares {size} bytes uncompressed from {dlen}")
            data = _decompress(kind, self._f.read(dlen), size)
        self._cache = (chunk_pos, data)
        return data

    def _head(self, file: int, chunk_pos: int, offset: int):
        """The first bytes of a message: of an uncompressed chunk read from the file (a few hundred bytes,
        not the chunk), else from its chunk."""
        kind, dlen, _, datapos = self._chunks[chunk_pos]
        if kind != b"none" or self._cache[0] == chunk_pos:
            return self._raw(file, chunk_pos, offset)[:16]
        while True:
            self._f.seek(datapos + offset)
            buf = self._f.read(4096)
            (hlen,) = struct.unpack_from("<I", buf, 0)
            if hlen + 24 > len(buf) or offset + 8 + hlen > dlen:
                return self._raw(file, chunk_pos, offset)[:16]
            fields = _fields(buf[4:4 + hlen])
            (mlen,) = struct.unpack_from("<I", buf, 4 + hlen)
            if fields.get("op") != bytes([OP_CONNECTION]):      # rosbags' index may point at a connection
                return buf[8 + hlen:8 + hlen + min(16, mlen)]
            offset += 8 + hlen + mlen

    def _raw(self, file: int, chunk_pos: int, offset: int):
        data = self._chunk(chunk_pos)
        fields, s, dlen, _ = _record(data, offset, len(data))
        while fields["op"][0] == OP_CONNECTION:     # rosbags' index may point at a connection record
            fields, s, dlen, _ = _record(data, s + dlen, len(data))
        return memoryview(data)[s:s + dlen]

    def close(self) -> None:
        self._f.close()
        self._cache = (-1, b"")
