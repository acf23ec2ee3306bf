"""Mutators of the lsw fuzz harness (see scripts/fuzz.py): each takes the bytes of a file and a seeded
``random.Random`` and returns (new bytes, a short name of what it did)."""
from __future__ import annotations

import random
import re
import struct
import zlib
from pathlib import Path

INTERESTING_NUMBERS = ["nan", "NaN", "inf", "-inf", "1e308", "-1e308", "-1", "0", "-0", "1e9", "100000000",
                       "4294967296", "9223372036854775808", "1" * 40, "abc", "", "0x10", "1_000", "1e-320", "+5", "٣"]


# ------------------------------------------------------------------------------------------ mutators
def _flip_bits(b: bytes, r: random.Random) -> tuple[bytes, str]:
    if not b:
        return b"\x00", "flip(empty)"
    a = bytearray(b)
    for _ in range(r.randint(1, 8)):
        a[r.randrange(len(a))] ^= 1 << r.randrange(8)
    return bytes(a), "flip_bits"


def _set_bytes(b: bytes, r: random.Random) -> tuple[bytes, str]:
    if not b:
        return b"\xff", "set(empty)"
    a = bytearray(b)
    for _ in range(r.randint(1, 4)):
        a[r.randrange(len(a))] = r.choice([0, 0xFF, 0x7F, 0x80, 0x0A, 0x20])
    return bytes(a), "set_bytes"


def _truncate(b: bytes, r: random.Random) -> tuple[bytes, str]:
    k = r.randrange(len(b) + 1) if b else 0
    return b[:k], f"truncate@{k}"


def _insert(b: bytes, r: random.Random) -> tuple[bytes, str]:
    k = r.randrange(len(b) + 1)
    junk = bytes(r.randrange(256) for _ in range(r.randint(1, 64)))
    return b[:k] + junk + b[k:], f"insert@{k}"


def _delete(b: bytes, r: random.Random) -> tuple[bytes, str]:
    if len(b) < 2:
        return b, "delete(noop)"
    i = r.randrange(len(b))
    j = min(len(b), i + r.randint(1, 256))
    return b[:i] + b[j:], f"delete@{i}:{j}"


def _duplicate(b: bytes, r: random.Random) -> tuple[bytes, str]:
    if not b:
        return b, "dup(noop)"
    i = r.randrange(len(b))
    j = min(len(b), i + r.randint(1, 512))
    return b[:j] + b[i:j] * r.randint(1, 8) + b[j:], f"duplicate@{i}:{j}"


def _append(b: bytes, r: random.Random) -> tuple[bytes, str]:
    return b + bytes(r.randrange(256) for _ in range(r.randint(1, 200))), "append_garbage"


BYTE_MUTATORS = [_flip_bits, _set_bytes, _truncate, _insert, _delete, _duplicate, _append]


def _lines(b: bytes) -> list[bytes]:
    return b.split(b"\n")


def _text_mutation(b: bytes, r: random.Random) -> tuple[bytes, str]:
    """Line / token level mutations of a text file."""
    lines = _lines(b)
    k = r.randrange(len(lines))
    op = r.choice(["dup_line", "swap_lines", "del_line", "number", "number", "number", "drop_token", "add_token",
                   "long_line", "non_utf8", "nul", "crlf", "reverse_lines", "many_lines"])
    if op == "dup_line":
        lines.insert(k, lines[k])
    elif op == "swap_lines" and len(lines) > 1:
        j = r.randrange(len(lines))
        lines[k], lines[j] = lines[j], lines[k]
    elif op == "del_line":
        del lines[k]
    elif op in ("number", "drop_token", "add_token"):
        toks = lines[k].split()
        if not toks:
            toks = [b"0"]
        t = r.randrange(len(toks))
        if op == "number":
            toks[t] = r.choice(INTERESTING_NUMBERS).encode()
        elif op == "drop_token":
            del toks[t]
        else:
            toks.insert(t, r.choice(INTERESTING_NUMBERS).encode() or b"x")
        lines[k] = b" ".join(toks)
    elif op == "long_line":
        lines[k] = lines[k] + b" " + b"9" * r.choice([1000, 70000])
    elif op == "non_utf8":
        lines[k] = lines[k] + b"\xff\xfe\xc3("
    elif op == "nul":
        lines[k] = b"\x00" + lines[k]
    elif op == "crlf":
        return b.replace(b"\n", b"\r\n"), op
    elif op == "reverse_lines":
        lines.reverse()
    elif op == "many_lines":
        lines = lines[:k] + [lines[k]] * 2000 + lines[k:]
    return b"\n".join(lines), f"{op}@{k}"


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def _inflate_image(b: bytes, r: random.Random) -> tuple[bytes, str]:
    """Declare a huge size in the header (PNG with a valid CRC, JPEG SOF, EXR dataWindow)."""
    w, h = r.choice([(100000, 100000), (65535, 65535), (30000, 30000), (1, 10 ** 8 // 1), (0, 12)])
    if b.startswith(b"\x89PNG") and b[12:16] == b"IHDR":
        ihdr = struct.pack(">II", w, min(h, 2 ** 31 - 1)) + b[24:29]
        return b[:8] + _png_chunk(b"IHDR", ihdr) + b[33:], f"png_ihdr={w}x{h}"
    if b.startswith(b"\xff\xd8"):
        i = b.find(b"\xff\xc0")
        if i > 0:
            return b[:i + 5] + struct.pack(">HH", min(h, 65535), min(w, 65535)) + b[i + 9:], f"jpeg_sof={w}x{h}"
    i = b.find(b"dataWindow\x00box2i\x00")
    if i >= 0:
        j = i + len(b"dataWindow\x00box2i\x00") + 4
        return b[:j] + struct.pack("<iiii", 0, 0, w - 1, h - 1) + b[j + 16:], f"exr_window={w}x{h}"
    return _flip_bits(b, r)


def _nest(kind: str, depth: int) -> bytes:
    if kind == "json":
        return b"[" * depth + b"]" * depth
    return b"a: " + b"[" * depth + b"]" * depth + b"\n"


def _yaml_bomb(levels: int = 9) -> bytes:
    out = [b"a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    for k in range(1, levels):
        out.append(b"a%d: &a%d [" % (k, k) + b", ".join([b"*a%d" % (k - 1)] * 9) + b"]")
    out.append(b"tracking: {iterations: *a%d}" % (levels - 1))
    return b"\n".join(out) + b"\n"


def _structured(kind: str, b: bytes, r: random.Random) -> tuple[bytes, str]:
    """Format-aware mutations: inflated counts, wrong types, nesting, bombs."""
    if kind == "ply":
        n = r.choice([10 ** 9, 2 ** 31, 2 ** 63, 2 ** 64 + 1, -1, "1e9", "0x10", 0])
        op = r.choice(["count", "count", "type", "list", "format", "extra_elem"])
        if op == "count":
            return _re_sub(rb"element vertex \d+", b"element vertex %s" % str(n).encode(), b), f"ply_count={n}"
        if op == "type":
            return b.replace(b"property float x", b"property " + r.choice([b"double", b"uchar", b"int", b"blob"]) +
                             b" x", 1), "ply_type"
        if op == "list":
            return b.replace(b"property float y", b"property list uchar int y", 1), "ply_list"
        if op == "format":
            return b.replace(b"binary_little_endian", r.choice([b"ascii", b"binary_big_endian"]), 1), "ply_format"
        return b.replace(b"end_header", b"element face %d\nproperty float q\nend_header" % r.choice([1, 10 ** 9]), 1), \
            "ply_extra_element"
    if kind == "g2o":
        op = r.choice(["big_ids", "huge_id", "nan", "tag", "fix"])
        lines = _lines(b)
        k = r.randrange(len(lines))
        toks = lines[k].split()
        if op == "big_ids":   # 10^8-range vertex ids: no allocation by id
            return b"".join(b"VERTEX_SE3:QUAT %d 0 0 0 0 0 0 1\n" % r.randrange(10 ** 8) for _ in range(50)) + b, \
                "g2o_ids_1e8"
        if op == "huge_id" and len(toks) > 1:
            toks[1] = r.choice([b"100000000", b"4611686018427387905", b"99999999999999999999", b"-3", b"1.5"])
        elif op == "nan" and len(toks) > 3:
            toks[r.randrange(2, len(toks))] = r.choice([b"nan", b"inf", b"-inf"])
        elif op == "tag":
            toks[:1] = [r.choice([b"VERTEX_SE2", b"EDGE_SE3:QUAT", b"#c", b"FIX", b"VERTEX_SE3:QUAT"])]
        elif op == "fix":
            toks = [b"FIX", r.choice([b"0", b"x", b"99999999999999999999"])]
        lines[k] = b" ".join(toks)
        return b"\n".join(lines), f"g2o_{op}@{k}"
    if kind == "yaml":
        op = r.choice(["nest", "bomb", "type", "bigint", "tag", "keys", "inherit"])
        if op == "nest":
            return _nest("yaml", r.choice([200, 5000, 50000])), "yaml_nest"
        if op == "bomb":
            return _yaml_bomb(r.choice([6, 9])), "yaml_alias_bomb"
        if op == "type":
            return b + b"\n" + r.choice([b"tracking: {iterations: 'ten'}", b"tracking: 5", b"mapping: [1, 2]",
                                         b"fx: '500'", b"width: 1e400", b"run: {seed: .nan}"]) + b"\n", "yaml_type"
        if op == "bigint":
            return b + b"\ntracking: {iterations: " + b"9" * 5000 + b"}\n", "yaml_bigint"
        if op == "tag":
            return b"!!python/object/apply:os.system ['echo pwned']\n", "yaml_python_tag"
        if op == "keys":
            return b + b"\n? [a, b]\n: 1\n", "yaml_complex_key"
        return b.replace(b"inherit_from: synthetic", r.choice([b"inherit_from: [a, b]", b"inherit_from: 5",
                                                               b"inherit_from: /etc/passwd",
                                                               b"inherit_from: ../../../../etc/hostname"]), 1) or b, \
            "yaml_inherit"
    if kind == "json":
        op = r.choice(["nest", "type", "nan", "big"])
        if op == "nest":
            return _nest("json", r.choice([500, 100000])), "json_nest"
        if op == "type":
            for key in (b'"fl_x"', b'"w"', b'"frames"', b'"transform_matrix"', b'"file_path"'):
                if key in b and r.random() < 0.5:
                    return _re_sub(key + rb":\s*", key + b": " + r.choice([b'"abc", "_x":', b"{}, \"_x\":",
                                                                           b"null, \"_x\":", b"true, \"_x\":"]), b), \
                        f"json_type {key.decode()}"
            return b"[1, 2, 3]", "json_not_object"
        if op == "nan":
            return _re_sub(rb"-?\d+\.\d+", r.choice([b"NaN", b"Infinity", b"-Infinity", b"1e999"]), b, 1), "json_nan"
        return _re_sub(rb'"(w|h)":\s*\d+', b'"w": 100000', b, 1), "json_big_size"
    return _flip_bits(b, r)


def _re_sub(pattern: bytes, repl: bytes, b: bytes, count: int = 1) -> bytes:
    return re.sub(pattern, lambda m: repl, b, count=count)


def mutate_file(path: Path, kind: str, r: random.Random, images: dict | None = None) -> list[str]:
    """Apply 1-3 mutations to ``path`` (kind: ply, g2o, yaml, json, text, image, ckpt, bin); returns their names."""
    done = []
    for _ in range(r.choice([1, 1, 1, 2, 3])):
        data = path.read_bytes() if path.exists() else b""
        u = r.random()
        if kind == "image" and images and u < 0.25:   # another image in its place: size, dtype, channels
            name = r.choice(sorted(images))
            path.write_bytes(images[name])
            done.append(f"replace_with:{name}")
            continue
        if kind == "image" and u < 0.45:
            data, what = _inflate_image(data, r)
        elif kind in ("ply", "g2o", "yaml", "json") and u < 0.4:
            data, what = _structured(kind, data, r)
        elif kind in ("g2o", "yaml", "json", "text") and u < 0.75:
            data, what = _text_mutation(data, r)
        elif u < 0.03:
            data, what = b"", "empty"
        elif u < 0.05:
            path.unlink(missing_ok=True)
            done.append("delete_file")
            continue
        else:
            data, what = r.choice(BYTE_MUTATORS)(data, r)
        path.write_bytes(data)
        done.append(what)
    return done
