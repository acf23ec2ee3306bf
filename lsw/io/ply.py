"""The standard 3D Gaussian Splatting PLY (as written by the reference 3DGS code, read by viewers
and by OpenCV 5's ``cv2.loadGaussianSplats``).

Binary little-endian, one ``vertex`` element with float32 properties
``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3``:
opacity is the logit (pre-sigmoid), scale the log scale, rot the (unnormalised) quaternion w, x,
y, z, normals are 0, and ``f_dc = (rgb - 0.5) / C0`` with C0 = 0.28209479177387814 (degree-0
spherical harmonic), so a viewer's ``0.5 + C0 * f_dc`` gives back the colour.

The reader checks the header (format, one vertex element, property types, the required
properties) and that the vertex count fits the file size before allocating; extra float
properties (``f_rest_*`` etc.) are ignored; a vertex with a NaN / inf in a required property is
an error (ValueError naming the file and the first such vertex). Means, log scales, quaternions and opacity logits
round-trip bit-exactly; colours too wherever float32 allows (see :func:`f_dc_to_rgb`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lsw.io.atomic import atomic_open

C0 = 0.28209479177387814
PROPERTIES = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
              "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
REQUIRED = [p for p in PROPERTIES if p not in ("nx", "ny", "nz")]
_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
          "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_MAX_HEADER = 64 * 1024


def _as(name, a, shape_tail, n=None):
    a = np.asarray(a, dtype=np.float32)
    if a.ndim != 1 + len(shape_tail) or tuple(a.shape[1:]) != shape_tail or (n is not None and a.shape[0] != n):
        want = ("N",) + shape_tail
        raise ValueError(f"write_gaussians_ply: {name} must have shape {want} with N={n}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"write_gaussians_ply: {name} contains non-finite values")
    return a


def write_gaussians_ply(path, means, log_scales, quats, opacity_logits, colors) -> Path:
    """Write N Gaussians: means (N,3) m, log_scales (N,3), quats (N,4) wxyz, opacity_logits (N,),
    colors (N,3) RGB; returns the Path. Atomic."""
    means = _as("means", means, (3,))
    n = means.shape[0]
    log_scales = _as("log_scales", log_scales, (3,), n)
    quats = _as("quats", quats, (4,), n)
    opacity = _as("opacity_logits", np.asarray(opacity_logits).reshape(-1), (), n)
    colors = _as("colors", colors, (3,), n)
    rec = np.zeros(n, dtype=np.dtype([(p, "<f4") for p in PROPERTIES]))
    for k, p in enumerate("xyz"):
        rec[p] = means[:, k]
    f_dc = rgb_to_f_dc(colors)
    for k in range(3):
        rec[f"f_dc_{k}"] = f_dc[:, k]
        rec[f"scale_{k}"] = log_scales[:, k]
    rec["opacity"] = opacity
    for k in range(4):
        rec[f"rot_{k}"] = quats[:, k]
    header = "ply\nformat binary_little_endian 1.0\n" f"element vertex {n}\n"
    header += "".join(f"property float {p}\n" for p in PROPERTIES) + "end_header\n"
    with atomic_open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())
    return Path(path)


def _parse_header(path: Path, f):
    first = f.readline(64)
    if first.rstrip(b"\r\n") != b"ply":
        raise ValueError(f"{path}: not a PLY file (first line {first[:20]!r})")
    read = len(first)
    fmt = None
    elements = []  # (name, count, [(prop, dtype)])
    while True:
        line = f.readline(1024)
        read += len(line)
        if not line or read > _MAX_HEADER:
            raise ValueError(f"{path}: PLY header has no end_header within {_MAX_HEADER} bytes")
        s = line.decode("ascii", errors="replace").strip()
        if s == "end_header":
            break
        parts = s.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            fmt = " ".join(parts[1:])
        elif parts[0] == "element" and len(parts) == 3:
            try:
                count = int(parts[2])
            except ValueError:
                raise ValueError(f"{path}: bad element count {parts[2]!r}") from None
            if count < 0:
                raise ValueError(f"{path}: negative element count {count}")
            elements.append((parts[1], count, []))
        elif parts[0] == "property" and elements:
            if len(parts) != 3 or parts[1] == "list":
                raise ValueError(f"{path}: unsupported property line {s!r} (list properties are not supported)")
            if parts[1] not in _TYPES:
                raise ValueError(f"{path}: unknown property type {parts[1]!r}")
            elements[-1][2].append((parts[2], "<" + _TYPES[parts[1]]))
        else:
            raise ValueError(f"{path}: unexpected PLY header line {s!r}")
    if fmt != "binary_little_endian 1.0":
        raise ValueError(f"{path}: PLY format {fmt!r} is not supported (need binary_little_endian 1.0)")
    return read, elements


def read_gaussians_ply(path) -> dict:
    """Read a 3DGS PLY -> dict of float32 arrays: means (N,3), log_scales (N,3), quats (N,4) wxyz,
    opacity_logits (N,), colors (N,3) = 0.5 + C0 * f_dc (not clipped)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: PLY file not found")
    size = path.stat().st_size
    with open(path, "rb") as f:
        header_len, elements = _parse_header(path, f)
        if not elements or elements[0][0] != "vertex":
            raise ValueError(f"{path}: the first PLY element must be 'vertex'")
        if len(elements) > 1:
            raise ValueError(f"{path}: unexpected PLY elements after vertex ({', '.join(e[0] for e in elements[1:])})")
        _, n, props = elements[0]
        names = [p for p, _ in props]
        missing = [p for p in REQUIRED if p not in names]
        if missing:
            raise ValueError(f"{path}: not a 3DGS PLY, missing properties {', '.join(missing)}")
        if len(set(names)) != len(names):
            raise ValueError(f"{path}: duplicate PLY property names")
        dtype = np.dtype(props)
        if size - header_len != n * dtype.itemsize:
            raise ValueError(f"{path}: header declares {n} vertices of {dtype.itemsize} bytes "
                             f"({n * dtype.itemsize} bytes) but the file has {size - header_len} bytes of data")
        rec = np.fromfile(f, dtype=dtype, count=n)
    if rec.shape[0] != n:
        raise ValueError(f"{path}: truncated vertex data")

    def cols(keys):
        return np.stack([rec[k].astype(np.float32) for k in keys], axis=1)

    finite = np.ones(n, dtype=bool)
    for k in REQUIRED:
        finite &= np.isfinite(rec[k])
    if not finite.all():      # NaN / inf would render as garbage or poison an optimiser: never silently
        raise ValueError(f"{path}: {int((~finite).sum())} of {n} vertices have non-finite values "
                         f"(first: vertex {int(np.flatnonzero(~finite)[0])})")
    f_dc = cols(["f_dc_0", "f_dc_1", "f_dc_2"])
    return {
        "means": cols(["x", "y", "z"]),
        "log_scales": cols(["scale_0", "scale_1", "scale_2"]),
        "quats": cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
        "opacity_logits": rec["opacity"].astype(np.float32),
        "colors": f_dc_to_rgb(f_dc),
    }


def rgb_to_f_dc(rgb) -> np.ndarray:
    """RGB -> degree-0 SH coefficient f_dc = (rgb - 0.5) / C0 (computed in float64, stored float32)."""
    return ((np.asarray(rgb, dtype=np.float64) - 0.5) / C0).astype(np.float32)


def f_dc_to_rgb(f_dc) -> np.ndarray:
    """Inverse of :func:`rgb_to_f_dc`: 0.5 + C0 * f_dc as float32, choosing among the float32
    neighbours the value that :func:`rgb_to_f_dc` maps back to f_dc, so colours written by lsw
    read back bit-exactly wherever float32 allows it (all colours >= 0.25; below, several float32
    colours share one f_dc and the error is < 4e-8)."""
    f = np.asarray(f_dc, dtype=np.float32)
    c0 = (f.astype(np.float64) * C0 + 0.5).astype(np.float32)
    out = c0.copy()
    done = rgb_to_f_dc(c0) == f
    for cand in (np.nextafter(c0, np.float32(np.inf)), np.nextafter(c0, np.float32(-np.inf))):
        ok = ~done & (rgb_to_f_dc(cand) == f)
        out[ok] = cand[ok]
        done |= ok
    return out
