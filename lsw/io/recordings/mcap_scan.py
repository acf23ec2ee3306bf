"""An MCAP file without a usable summary, read by scanning its records from the start.

An MCAP file whose recorder was killed or that was cut short has no footer (rosbags: "File end magic
is invalid"), so neither its summary nor its chunk indexes can be used. :class:`McapScan` walks the data
section record by record (``magic, then records: opcode u8, length u64, body``): schema (0x03), channel
(0x04), message (0x05) and chunk (0x06: ``start u64, end u64, uncompressed size u64, crc u32,
compression string, records length u64, records``; none / zstd / lz4) records; the records inside a
chunk are walked the same way. Message index, attachment, metadata and summary records are skipped;
the walk ends at a footer or data end record, or at the first record that is cut short or does not
parse. Of a chunk cut short, the whole records that its part in the file holds (decompressed as far as
the compressed stream goes) are used; ``damage`` says where the walk stopped.

Every declared length is checked against what is left of the file (or chunk) before anything is read;
a chunk's CRC is checked when it has one; one chunk is in memory at a time. Index rows
(:mod:`~lsw.io.recordings.scan_index`): ``a`` the chunk record's position (-1 for a message outside
chunks), ``b`` the message record's offset in the uncompressed chunk (or in the file).
"""
from __future__ import annotations

import struct
import sys
import zlib
from pathlib import Path

from lsw.io.recordings.scan_index import CutShort, ScannedMessages

MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
_MAX_CHUNK = 1 << 31           # an uncompressed chunk larger than this is refused, not allocated
_MSG_HEAD = struct.Struct("<HIQQ")


def _string(buf, pos: int, end: int) -> tuple[str, int]:
    if pos + 4 > end:
        raise CutShort("string length cut short")
    (n,) = struct.unpack_from("<I", buf, pos)
    if n > end - pos - 4:
        raise CutShort(f"string of {n} bytes longer than its record")
    return bytes(buf[pos + 4:pos + 4 + n]).decode("utf-8", "replace"), pos + 4 + n


def _decompressor(kind: str):
    """A streaming decompressor (``.decompress(bytes) -> bytes``) of a chunk compression."""
    if kind == "zstd":
        if sys.version_info >= (3, 14):
            from compression import zstd
        else:
            from backports import zstd     # installed with rosbags
        return zstd.ZstdDecompressor()
    if kind == "lz4":
        from lz4.frame import LZ4FrameDecompressor   # installed with rosbags
        return LZ4FrameDecompressor()
    raise CutShort(f"unknown chunk compression {kind!r}")


class McapScan(ScannedMessages):
    """The scanned file (module doc): ``connections``, ``message_count``, ``damage``."""

    def __init__(self, path):
        self._start(Path(path))
        self._f = self.path.open("rb")
        self._size = self.path.stat().st_size
        self._schemas: dict[int, tuple] = {}     # schema id -> (name, encoding, data)
        self._channels: dict[int, int] = {}      # channel id -> lsw connection id
        self._chunks: dict[int, tuple] = {}      # chunk position -> (compression, data position, length, size, crc, whole)
        self._cache = (-1, b"")
        rows: list = []
        if self._f.read(8) != MAGIC:
            self._f.close()
            raise ValueError(f"{self.path}: not an MCAP file (magic bytes missing)")
        try:
            self._walk(8, rows)
        except (CutShort, struct.error, OSError, zlib.error) as exc:
            self.damage = f"the file is damaged or cut short ({exc})"
        except BaseException:
            self._f.close()
            raise
        else:
            if not self._ended:
                self.damage = "the file is cut short (no data end or footer record: the recorder did not close it)"
            elif not self._has_footer():
                self.damage = "the summary and footer after the data are cut short (the data records are whole)"
        self._finish(rows)

    # ---- the walk ----------------------------------------------------------------------------------
    def _walk(self, pos: int, rows: list) -> None:
        self._ended = False
        while pos < self._size:
            if pos + 9 > self._size:
                raise CutShort(f"record at byte {pos} is cut short (opcode and length)")
            self._f.seek(pos)
            op, length = struct.unpack("<BQ", self._f.read(9))
            body, left = pos + 9, self._size - pos - 9
            if op in (OP_FOOTER, OP_DATA_END):
                self._ended = True
                return
            if op == OP_CHUNK:
                self._chunk_record(pos, length, min(length, left), rows)
            elif length > left:
                raise CutShort(f"record at byte {pos} is cut short ({length} bytes declared, {left} left)")
            elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                self._f.seek(body)
                self._record(op, self._f.read(length), 0, length, -1, body, rows)
            elif op == 0:                              # zeros where records were to come
                raise CutShort(f"record at byte {pos} has opcode 0")
            if length > left:
                raise CutShort(f"chunk at byte {pos} is cut short ({length} bytes declared, {left} left)")
            pos = body + length

    def _chunk_record(self, pos: int, length: int, present: int, rows: list) -> None:
        """Index the chunk record at ``pos`` (``present`` of its ``length`` body bytes in the file)."""
        self._f.seek(pos + 9)
        head = self._f.read(min(present, 4096))
        if len(head) < 28:
            raise CutShort(f"chunk at byte {pos} is cut short (its header)")
        _, _, size, crc = struct.unpack_from("<QQQI", head, 0)
        kind, p = _string(head, 28, len(head))
        if p + 8 > len(head):
            raise CutShort(f"chunk at byte {pos} is cut short (its header)")
        (clen,) = struct.unpack_from("<Q", head, p)
        if size > _MAX_CHUNK or clen > length - p - 8:
            raise CutShort(f"chunk at byte {pos} declares {size} bytes ({clen} stored) in a record of {length}")
        data_pos = pos + 9 + p + 8
        whole = present == length
        self._chunks[pos] = (kind, data_pos, min(clen, present - p - 8), size, crc, whole)
        data = self._chunk(pos)
        end, off = len(data), 0
        while off < end:
            if off + 9 > end:
                break
            op, rlen = struct.unpack_from("<BQ", data, off)
            if rlen > end - off - 9:
                break                                  # the rest of a chunk cut short
            if op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                self._record(op, data, off + 9, off + 9 + rlen, pos, off, rows)
            off += 9 + rlen
        if whole and off != end:
            raise CutShort(f"chunk at byte {pos} holds a record running past its end")

    def _record(self, op: int, buf, start: int, end: int, chunk: int, offset: int, rows: list) -> None:
        if op == OP_MESSAGE:
            if end - start < _MSG_HEAD.size:
                raise CutShort(f"message record of {end - start} bytes")
            channel, _, log_time, _ = _MSG_HEAD.unpack_from(buf, start)
            if channel in self._channels:
                rows.append((log_time, 0, chunk, offset, self._channels[channel]))
        elif op == OP_SCHEMA:
            (sid,) = struct.unpack_from("<H", buf, start)
            name, p = _string(buf, start + 2, end)
            encoding, p = _string(buf, p, end)
            data, _ = _string(buf, p, end)
            self._schemas[sid] = (name, encoding, data)
        else:
            cid, sid = struct.unpack_from("<HH", buf, start)
            topic, p = _string(buf, start + 4, end)
            encoding, _ = _string(buf, p, end)
            if encoding != "cdr":
                raise ValueError(f"{self.path}: channel {topic} has message encoding {encoding!r} (ROS 2 bags are cdr)")
            name, fmt, data = self._schemas.get(sid, ("", "", ""))
            if not name:
                raise CutShort(f"channel {topic} names schema {sid}, which comes before no schema record")
            self._channels[cid] = self._connection(topic, name, data, "idl" if "idl" in fmt else "msg")

    def _has_footer(self) -> bool:
        if self._size < 8 + 37:
            return False
        self._f.seek(self._size - 37)
        tail = self._f.read(37)
        return tail[0] == OP_FOOTER and tail[-8:] == MAGIC

    # ---- reading -----------------------------------------------------------------------------------
    def _chunk(self, pos: int) -> bytes:
        """The uncompressed records of the chunk at ``pos`` (of a chunk cut short: as far as they go)."""
        if self._cache[0] == pos:
            return self._cache[1]
        kind, data_pos, clen, size, crc, whole = self._chunks[pos]
        self._f.seek(data_pos)
        stored = self._f.read(clen)
        if kind == "":
            data = stored
        else:
            d = _decompressor(kind)
            try:
                data = d.decompress(stored, size + 1)      # no more than declared (+1 to see an excess)
            except Exception as exc:    # a damaged stream: zstd / lz4 raise their own error classes
                if whole:
                    raise CutShort(f"chunk at byte {pos} does not decompress ({exc})") from None
                data = b""
        if len(data) > size or (whole and len(data) != size):
            raise CutShort(f"chunk at byte {pos} decompresses to {len(data)} bytes, {size} declared")
        if whole and crc and zlib.crc32(data) != crc:
            raise CutShort(f"chunk at byte {pos} fails its CRC")
        self._cache = (pos, data)
        return data

    def _head(self, file: int, chunk: int, offset: int):
        """The first bytes of a message: of an uncompressed chunk read in place, else from its chunk."""
        if chunk < 0 or self._chunks[chunk][0] != "" or self._cache[0] == chunk:
            return self._raw(file, chunk, offset)[:16]
        self._f.seek(self._chunks[chunk][1] + offset)
        buf = self._f.read(9 + _MSG_HEAD.size + 16)
        (rlen,) = struct.unpack_from("<Q", buf, 1)
        return buf[9 + _MSG_HEAD.size:9 + min(rlen, _MSG_HEAD.size + 16)]

    def _raw(self, file: int, chunk: int, offset: int):
        if chunk < 0:
            self._f.seek(offset)
            data, start = self._f.read(_record_length(self._f, offset)), 0
        else:
            data = self._chunk(chunk)
            (rlen,) = struct.unpack_from("<Q", data, offset + 1)
            data, start = memoryview(data)[offset + 9:offset + 9 + rlen], 0
        return data[start + _MSG_HEAD.size:]

    def close(self) -> None:
        self._f.close()
        self._cache = (-1, b"")


def _record_length(f, body: int) -> int:
    """The body length of the record whose body starts at file position ``body``."""
    f.seek(body - 8)
    (n,) = struct.unpack("<Q", f.read(8))
    f.seek(body)
    return n
