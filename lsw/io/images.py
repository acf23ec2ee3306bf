"""Safe image reading (cv2 imported lazily).

Every failure is a one-line error naming the file: FileNotFoundError for a missing file,
ValueError for an empty, unreadable/corrupt file or an unexpected dtype / channel count.

Files are untrusted: before anything is decoded, the size the header declares (PNG IHDR, JPEG SOFn,
TIFF first IFD, OpenEXR ``dataWindow``; :func:`declared_size`) is checked against

- ``MAX_IMAGE_PIXELS`` (``LSW_MAX_IMAGE_PIXELS`` in the environment, default 2^26 = 67 Mpixel, e.g.
  8192 x 8192; also passed to OpenCV as ``OPENCV_IO_MAX_IMAGE_PIXELS`` unless that is set), and
- what the file size can hold: a PNG cannot decode to more than ~1032 times its compressed bytes
  (deflate's limit; ``_MAX_RATIO``), other formats are allowed 4096 times.

So a 1 kB file declaring 100000 x 100000 pixels is refused, not handed to a decoder that allocates for
it. Truncated PNG / JPEG files are refused (decoders fill them with grey silently), and OpenCV's own
errors (``cv2.error``) become ValueErrors naming the file.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

def _env_pixels(default: int = 1 << 26) -> int:
    try:
        value = int(os.environ.get("LSW_MAX_IMAGE_PIXELS", default))
    except ValueError:
        return default
    return value if value > 0 else default


MAX_IMAGE_PIXELS = _env_pixels()
_MAX_RATIO = {"png": 1100, "jpeg": 4096, "tiff": 4096, "exr": 4096}


def _cv2():
    os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_IMAGE_PIXELS))
    import cv2

    return cv2


def _imread(path, flags) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image file not found")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: image file is empty")
    # np.fromfile + imdecode: handles non-ASCII paths and never returns a partial image silently
    return decode_image(np.fromfile(str(path), dtype=np.uint8), path, flags)


def decode_image(buf, source, flags=None) -> np.ndarray:
    """Decode an encoded image (PNG / JPEG / TIFF / EXR bytes or a uint8 array) as stored (OpenCV
    channel order, ``IMREAD_UNCHANGED`` unless ``flags``), with the checks of the module doc; errors
    name ``source`` (a file, or e.g. "bag.mcap /camera/color/image_raw/compressed message 12")."""
    cv2 = _cv2()
    buf = np.frombuffer(buf, dtype=np.uint8) if not isinstance(buf, np.ndarray) else buf.reshape(-1).view(np.uint8)
    if buf.size == 0:
        raise ValueError(f"{source}: image is empty")
    _check_complete(source, buf)
    _check_declared_size(source, buf)
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED if flags is None else flags)
    except cv2.error as exc:
        first = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        raise ValueError(f"{source}: cannot decode image ({first.strip()[:200]})") from None
    if img is None or img.size == 0:
        raise ValueError(f"{source}: cannot decode image (corrupt or unsupported format)")
    return img


def declared_size(buf) -> tuple[str, int, int, int] | None:
    """(format, width, height, decoded bytes per pixel) that the header of an encoded image declares
    (PNG, JPEG, TIFF, OpenEXR), or None for another format or a header too short/corrupt to say."""
    b = bytes(buf[:65536]) if not isinstance(buf, bytes) else buf[:65536]
    try:
        if b.startswith(b"\x89PNG\r\n\x1a\n") and b[12:16] == b"IHDR":
            w, h, depth, ctype = struct.unpack(">IIBB", b[16:26])
            channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(ctype, 4)
            return "png", w, h, channels * max(1, depth // 8)
        if b.startswith(b"\xff\xd8"):
            return _jpeg_size(b)
        if b[:4] in (b"II*\x00", b"MM\x00*"):
            return _tiff_size(b)
        if b.startswith(b"\x76\x2f\x31\x01"):
            return _exr_size(b)
    except struct.error:
        return None
    return None


def _jpeg_size(b: bytes):
    i = 2
    while i + 9 < len(b):
        if b[i] != 0xFF:               # garbage between segments: skip to the next marker, as libjpeg does
            i = b.find(b"\xff", i)
            if i < 0:
                return None
            continue
        marker = b[i + 1]
        if marker == 0xFF:             # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", b[i + 2:i + 4])
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            _, h, w, ncomp = struct.unpack(">BHHB", b[i + 4:i + 10])
            return "jpeg", w, h, max(1, ncomp)
        if marker == 0xDA or length < 2:   # start of scan before a frame header / corrupt
            return None
        i += 2 + length
    return None


def _tiff_size(b: bytes):
    e = "<" if b[:2] == b"II" else ">"
    (ifd,) = struct.unpack(e + "I", b[4:8])
    (n,) = struct.unpack(e + "H", b[ifd:ifd + 2])
    tags = {}
    for k in range(min(n, 512)):
        tag, typ, count = struct.unpack(e + "HHI", b[ifd + 2 + 12 * k:ifd + 10 + 12 * k])
        field = b[ifd + 10 + 12 * k:ifd + 14 + 12 * k]
        if typ == 3:
            tags[tag] = struct.unpack(e + "H", field[:2])[0]
        elif typ == 4:
            tags[tag] = struct.unpack(e + "I", field)[0]
    if 256 not in tags or 257 not in tags:
        return None
    bits = tags.get(258, 8) if tags.get(277, 1) == 1 else 8     # several samples: the first offset is a pointer
    return "tiff", tags[256], tags[257], max(1, tags.get(277, 1)) * max(1, bits // 8)


def _exr_size(b: bytes):
    i = 8
    while i < len(b):
        end = b.index(b"\0", i)
        name = b[i:end]
        if not name:
            return None
        tend = b.index(b"\0", end + 1)
        typ = b[end + 1:tend]
        (size,) = struct.unpack("<i", b[tend + 1:tend + 5])
        value = b[tend + 5:tend + 5 + size]
        if name == b"dataWindow" and typ == b"box2i" and size == 16:
            x0, y0, x1, y1 = struct.unpack("<iiii", value)
            return "exr", x1 - x0 + 1, y1 - y0 + 1, 4
        if size < 0:
            return None
        i = tend + 5 + size
    return None


def _check_declared_size(path, buf: np.ndarray) -> None:
    """Refuse a header that declares more pixels than MAX_IMAGE_PIXELS or than the file can hold."""
    try:
        info = declared_size(buf)
    except ValueError:     # bytes.index: no terminator in an EXR header
        info = None
    if info is None:
        return
    fmt, w, h, bpp = info
    if w <= 0 or h <= 0:
        raise ValueError(f"{path}: {fmt.upper()} header declares an empty image ({w}x{h})")
    if w * h > MAX_IMAGE_PIXELS:
        raise ValueError(f"{path}: {fmt.upper()} header declares {w}x{h} pixels, more than the limit of "
                         f"{MAX_IMAGE_PIXELS} (set LSW_MAX_IMAGE_PIXELS to raise it)")
    if w * h * bpp > _MAX_RATIO[fmt] * buf.size + 65536:
        raise ValueError(f"{path}: {fmt.upper()} header declares {w}x{h} pixels ({w * h * bpp} bytes decoded) but "
                         f"the file has only {buf.size} bytes (corrupt or truncated)")


def _check_complete(path, buf: np.ndarray) -> None:
    """Reject truncated PNG / JPEG files: decoders fill a truncated image with grey silently."""
    head = buf[:8].tobytes()
    tail = buf[-4096:].tobytes()
    if head.startswith(b"\x89PNG") and b"IEND" not in tail[-64:]:
        raise ValueError(f"{path}: truncated PNG (no IEND chunk at the end)")
    if head.startswith(b"\xff\xd8") and b"\xff\xd9" not in tail:
        raise ValueError(f"{path}: truncated JPEG (no end-of-image marker)")


COLOR_SCALE_8BIT = np.float32(1.0 / 255.0)   # an 8-bit colour value v reads as float32(v) * this


def pack_color(rgb):
    """A colour image (H,W,3) float32 as uint8 where that is exact: when every value is an 8-bit one as
    ``read_color`` makes it (``unpack_color`` gives the same float32 values back bit for bit: 8-bit input
    that was not resampled); otherwise ``rgb`` unchanged. 4× less memory for stored keyframes."""
    a = np.asarray(rgb)
    if a.dtype != np.float32 or a.size == 0 or not np.isfinite(a).all() or a.min() < 0.0 or a.max() > 1.0:
        return rgb
    q = np.rint(a / COLOR_SCALE_8BIT).astype(np.uint8)
    return q if np.array_equal(unpack_color(q), a) else rgb


def unpack_color(img) -> np.ndarray:
    """(H,W,3) float32 in [0,1] of an image ``pack_color`` made (uint8), or the image itself (float32)."""
    a = np.asarray(img)
    if a.dtype == np.uint8:           # float32(v) * float32(1/255) in one pass
        return np.multiply(a, COLOR_SCALE_8BIT, dtype=np.float32)
    return a


def read_color(path) -> np.ndarray:
    """Read a colour image -> (H,W,3) float32 RGB in [0,1].

    Accepts 8-bit or 16-bit, 1/3/4 channels (grey is replicated, alpha dropped).
    """
    cv2 = _cv2()
    return color_from_bgr(_imread(path, cv2.IMREAD_UNCHANGED), path)


def color_from_bgr(img, source) -> np.ndarray:
    """A decoded colour image as OpenCV stores it (grey, BGR or BGRA; 8- or 16-bit) -> (H,W,3) float32
    RGB in [0,1]; ValueError naming ``source`` for another dtype or channel count."""
    cv2 = _cv2()
    path = source
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: colour image has dtype {img.dtype}, expected 8- or 16-bit")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise ValueError(f"{path}: colour image has shape {img.shape}, expected (H,W[,1|3|4])")
    if img.dtype == np.uint8:
        return unpack_color(img)       # the one 8-bit decode (pack_color's inverse)
    out = img.astype(np.float32)
    out *= np.float32(1.0 / 65535.0)
    return out


def read_depth_raw(path) -> np.ndarray:
    """Read a single-channel depth image as stored (uint16 PNG, or float32 TIFF/EXR) -> (H,W)."""
    cv2 = _cv2()
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2:
        raise ValueError(f"{path}: depth image has shape {img.shape}, expected one channel")
    if img.dtype not in (np.uint16, np.float32):
        raise ValueError(f"{path}: depth image has dtype {img.dtype}, expected uint16 (or float32)")
    return img


def read_depth(path, depth_scale: float, invalid_value: int | None = None) -> np.ndarray:
    """Read a depth image -> (H,W) float32 metres = stored / depth_scale, 0 = invalid.

    NaN, inf and negative values become 0, as does ``invalid_value`` (e.g. 65535 in 7-Scenes).
    """
    if not (depth_scale > 0 and np.isfinite(depth_scale)):
        raise ValueError(f"{path}: depth_scale must be a positive number, got {depth_scale!r}")
    return depth_from_raw(read_depth_raw(path), depth_scale, invalid_value)


def depth_from_raw(raw, depth_scale: float, invalid_value: int | None = None) -> np.ndarray:
    """Stored depth (H,W) uint16 or float32 -> float32 metres = stored / depth_scale, 0 = invalid (NaN,
    inf, negative and ``invalid_value`` of uint16 depth)."""
    depth = np.divide(raw, np.float32(depth_scale), dtype=np.float32)     # float32(raw) / float32(scale)
    if raw.dtype.kind == "f":          # integer depth / a finite positive scale: never NaN or negative
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    if invalid_value is not None and raw.dtype == np.uint16:
        depth[raw == invalid_value] = 0.0
    return depth


def image_size(path) -> tuple[int, int]:
    """(width, height) of an image file (decodes it)."""
    cv2 = _cv2()
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    return int(img.shape[1]), int(img.shape[0])
