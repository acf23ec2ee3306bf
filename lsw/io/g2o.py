"""g2o pose-graph files (3D): ``VERTEX_SE3:QUAT`` and ``EDGE_SE3:QUAT`` lines.

Line formats (whitespace separated)::

    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT   i j x y z qx qy qz qw  I11 I12 I13 I14 I15 I16 I22 ... I66   (21 upper-triangular entries)
    FIX id                                                                         (optional; recorded only)

The edge measurement is ``T_ij ≈ T_i⁻¹ T_j`` and its information matrix is ordered translation then
rotation (g2o's EdgeSE3 error is ``[t; qvec]``), which is lsw's translation-first convention, so it is
stored unchanged. Vertex ids may be any non-negative integers; they are mapped to node indices 0..N-1 in
increasing id order and kept in ``PoseGraph.node_ids`` for writing back. Edges whose ids are not
consecutive (``j != i + 1``) are marked ``is_loop=True``.

Files are untrusted: every line's field count and numbers are checked (finite, non-zero quaternion),
duplicate vertices and edges naming missing vertices raise ``ValueError`` with the file and line number.
Nothing is allocated from declared sizes (g2o has none); arrays grow with the lines actually read.
"""
from __future__ import annotations

import logging
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from lsw.geometry import quat_to_rotmat, rotmat_to_quat
from lsw.slam.pose_graph import Edge, PoseGraph

log = logging.getLogger(__name__)

VERTEX_TAG = "VERTEX_SE3:QUAT"
EDGE_TAG = "EDGE_SE3:QUAT"
_UPPER = np.triu_indices(6)
_MAX_ID = 2**62


def _numbers(tokens, path, lineno, what):
    try:
        vals = [float(t) for t in tokens]
    except ValueError:
        raise ValueError(f"{path}:{lineno}: {what}: non-numeric field") from None
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{path}:{lineno}: {what}: non-finite number")
    return vals


def _vertex_id(tok, path, lineno):
    try:
        v = int(tok)
    except ValueError:
        raise ValueError(f"{path}:{lineno}: vertex id {tok!r} is not an integer") from None
    if v < 0 or v > _MAX_ID:
        raise ValueError(f"{path}:{lineno}: vertex id {v} out of range")
    return v


def _pose_from_xyzq(vals, path, lineno):
    x, y, z, qx, qy, qz, qw = vals
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if n < 1e-9:
        raise ValueError(f"{path}:{lineno}: zero quaternion")
    if abs(n - 1.0) > 1e-3:
        log.debug("%s:%d: quaternion norm %.6g, normalised", path, lineno, n)
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(np.array([qw, qx, qy, qz]))
    T[:3, 3] = (x, y, z)
    return T


def read_g2o(path) -> PoseGraph:
    """Read a 3D g2o file -> PoseGraph (poses (N,4,4), edges, node_ids = sorted original vertex ids).

    Raises FileNotFoundError, or ValueError naming ``path:line`` for malformed lines, unsupported tags,
    duplicate vertices, self-loops and edges that name vertices not in the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"g2o file not found: {path}")
    vertices: dict[int, tuple[np.ndarray, int]] = {}
    raw_edges = []  # (id_i, id_j, T, info, lineno)
    n_indefinite = 0
    with open(path, "r", encoding="ascii", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            tokens = line.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            tag = tokens[0]
            if tag == VERTEX_TAG:
                if len(tokens) != 9:
                    raise ValueError(f"{path}:{lineno}: {VERTEX_TAG} needs 8 fields, got {len(tokens) - 1}")
                vid = _vertex_id(tokens[1], path, lineno)
                if vid in vertices:
                    raise ValueError(f"{path}:{lineno}: duplicate vertex id {vid} "
                                     f"(first on line {vertices[vid][1]})")
                vals = _numbers(tokens[2:], path, lineno, VERTEX_TAG)
                vertices[vid] = (_pose_from_xyzq(vals, path, lineno), lineno)
            elif tag == EDGE_TAG:
                if len(tokens) != 31:
                    raise ValueError(f"{path}:{lineno}: {EDGE_TAG} needs 30 fields, got {len(tokens) - 1}")
                a = _vertex_id(tokens[1], path, lineno)
                b = _vertex_id(tokens[2], path, lineno)
                if a == b:
                    raise ValueError(f"{path}:{lineno}: edge connects vertex {a} to itself")
                vals = _numbers(tokens[3:], path, lineno, EDGE_TAG)
                T = _pose_from_xyzq(vals[:7], path, lineno)
                info = np.zeros((6, 6))
                info[_UPPER] = vals[7:]
                info = info + np.triu(info, 1).T
                if np.linalg.eigvalsh(info)[0] < -1e-9 * max(1.0, np.abs(info).max()):
                    n_indefinite += 1
                raw_edges.append((a, b, T, info, lineno))
            elif tag == "FIX":
                continue  # the solver fixes one node itself (fixed_node argument)
            else:
                raise ValueError(f"{path}:{lineno}: unsupported g2o tag {tag!r} "
                                 f"(only {VERTEX_TAG}, {EDGE_TAG}, FIX)")
    if not vertices:
        raise ValueError(f"{path}: no {VERTEX_TAG} lines")
    ids = sorted(vertices)
    index = {vid: k for k, vid in enumerate(ids)}
    poses = np.stack([vertices[vid][0] for vid in ids])
    edges = []
    for a, b, T, info, lineno in raw_edges:
        for v in (a, b):
            if v not in index:
                raise ValueError(f"{path}:{lineno}: edge names vertex {v}, which the file does not define")
        i, j = index[a], index[b]
        edges.append(Edge(i, j, T, info, is_loop=(b != a + 1)))
    if n_indefinite:
        log.warning("%s: %d of %d edge information matrices are indefinite", path, n_indefinite, len(edges))
    return PoseGraph(poses, edges, node_ids=ids)


def _fmt(v: float) -> str:
    return repr(float(v))


def _xyzq(T: np.ndarray) -> list[str]:
    q = rotmat_to_quat(T[:3, :3])  # w x y z, w >= 0
    return [_fmt(T[0, 3]), _fmt(T[1, 3]), _fmt(T[2, 3]), _fmt(q[1]), _fmt(q[2]), _fmt(q[3]), _fmt(q[0])]


def format_g2o(graph: PoseGraph, poses: np.ndarray | None = None, edges=None) -> str:
    """g2o text of ``graph`` (vertices from ``poses`` if given, edges from ``edges`` if given)."""
    poses = graph.poses if poses is None else np.asarray(poses, dtype=np.float64)
    edges = graph.edges if edges is None else edges
    ids = graph.node_ids if graph.node_ids is not None else list(range(len(poses)))
    if len(ids) != len(poses):
        raise ValueError(f"format_g2o: {len(poses)} poses for {len(ids)} node ids")
    lines = []
    for vid, T in zip(ids, poses):
        lines.append(" ".join([VERTEX_TAG, str(int(vid))] + _xyzq(T)))
    for e in edges:
        info = np.asarray(e.information, dtype=np.float64)
        lines.append(" ".join([EDGE_TAG, str(int(ids[e.i])), str(int(ids[e.j]))] + _xyzq(e.T_ij)
                              + [_fmt(v) for v in info[_UPPER]]))
    return "\n".join(lines) + "\n"


def write_g2o(path, graph: PoseGraph, poses: np.ndarray | None = None, edges=None) -> Path:
    """Write ``graph`` (optionally with other ``poses`` / ``edges``) as g2o, atomically. Returns the path."""
    path = Path(path)
    text = format_g2o(graph, poses, edges)
    try:
        from lsw.io.atomic import atomic_write_bytes
    except ImportError:  # lsw.io.atomic not there yet: same behaviour, locally
        atomic_write_bytes = _atomic_write_bytes
    atomic_write_bytes(path, text.encode("ascii"))
    return path


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
