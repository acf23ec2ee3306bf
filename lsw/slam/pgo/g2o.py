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
from pathlib import Path

import numpy as np

from lsw.geometry import quat_to_rotmat, rotmat_to_quat
from lsw.slam.pgo.graph import Edge, PoseGraph

log = logging.getLogger(__name__)

VERTEX_TAG = "VERTEX_SE3:QUAT"
EDGE_TAG = "EDGE_SE3:QUAT"
_UPPER = np.triu_indices(6)
_MAX_ID = 2**62


def _to_float_array(rows, linenos, path, what):
    """rows: list of token lists -> (M,K) float64; names the first bad line on failure."""
    try:
        arr = np.array(rows, dtype=np.float64)
    except ValueError:
        for toks, ln in zip(rows, linenos):
            try:
                [float(t) for t in toks]
            except ValueError:
                raise ValueError(f"{path}:{ln}: {what}: non-numeric field") from None
        raise
    if arr.size and not np.isfinite(arr).all():
        k = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{path}:{linenos[k]}: {what}: non-finite number")
    return arr.reshape(len(rows), -1)


def _vertex_id(tok, path, lineno):
    try:
        v = int(tok)
    except ValueError:
        raise ValueError(f"{path}:{lineno}: vertex id {tok!r} is not an integer") from None
    if v < 0 or v > _MAX_ID:
        raise ValueError(f"{path}:{lineno}: vertex id {v} out of range")
    return v


def _poses_from_xyzq(vals, linenos, path):
    """(M,7) x y z qx qy qz qw -> (M,4,4); zero quaternions are an error."""
    q = vals[:, [6, 3, 4, 5]]  # w x y z
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(norm < 1e-9)
    if bad.size:
        raise ValueError(f"{path}:{linenos[int(bad[0])]}: zero quaternion")
    T = np.tile(np.eye(4), (len(vals), 1, 1))
    if len(vals):
        T[:, :3, :3] = quat_to_rotmat(q)
        T[:, :3, 3] = vals[:, :3]
    return T


def read_g2o(path, max_bytes: int = 1 << 31) -> PoseGraph:
    """Read a 3D g2o file -> PoseGraph (poses (N,4,4), edges, node_ids = sorted original vertex ids).

    Raises FileNotFoundError, or ValueError naming ``path:line`` for malformed lines, unsupported tags,
    duplicate vertices, self-loops and edges that name vertices not in the file; files larger than
    ``max_bytes`` are refused before reading (the parsed tokens take several times the file size).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"g2o file not found: {path}")
    size = path.stat().st_size
    if size > max_bytes:
        raise ValueError(f"{path}: {size} bytes is larger than the {max_bytes}-byte limit (max_bytes)")
    v_ids, v_rows, v_lines = [], [], []
    first_line: dict[int, int] = {}
    e_ids, e_rows, e_lines = [], [], []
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
                if vid in first_line:
                    raise ValueError(f"{path}:{lineno}: duplicate vertex id {vid} (first on line {first_line[vid]})")
                first_line[vid] = lineno
                v_ids.append(vid)
                v_rows.append(tokens[2:])
                v_lines.append(lineno)
            elif tag == EDGE_TAG:
                if len(tokens) != 31:
                    raise ValueError(f"{path}:{lineno}: {EDGE_TAG} needs 30 fields, got {len(tokens) - 1}")
                a = _vertex_id(tokens[1], path, lineno)
                b = _vertex_id(tokens[2], path, lineno)
                if a == b:
                    raise ValueError(f"{path}:{lineno}: edge connects vertex {a} to itself")
                e_ids.append((a, b))
                e_rows.append(tokens[3:])
                e_lines.append(lineno)
            elif tag == "FIX":
                continue  # the solver fixes one node itself (fixed_node argument)
            else:
                raise ValueError(f"{path}:{lineno}: unsupported g2o tag {tag!r} (only {VERTEX_TAG}, {EDGE_TAG}, FIX)")
    if not v_ids:
        raise ValueError(f"{path}: no {VERTEX_TAG} lines")
    v_vals = _to_float_array(v_rows, v_lines, path, VERTEX_TAG)
    v_poses = _poses_from_xyzq(v_vals, v_lines, path)
    order = np.argsort(np.asarray(v_ids, dtype=np.int64), kind="stable")
    ids = [v_ids[k] for k in order]
    poses = v_poses[order]
    index = {vid: k for k, vid in enumerate(ids)}
    edges = []
    if e_rows:
        e_vals = _to_float_array(e_rows, e_lines, path, EDGE_TAG)
        Z = _poses_from_xyzq(e_vals[:, :7], e_lines, path)
        info = np.zeros((len(e_rows), 6, 6))
        info[:, _UPPER[0], _UPPER[1]] = e_vals[:, 7:]
        info = info + np.triu(info, 1).transpose(0, 2, 1)
        scale = np.maximum(1.0, np.abs(info).max(axis=(1, 2)))
        n_indefinite = int((np.linalg.eigvalsh(info)[:, 0] < -1e-9 * scale).sum())
        if n_indefinite:
            log.warning("%s: %d of %d edge information matrices are indefinite", path, n_indefinite, len(e_rows))
        for k, ((a, b), ln) in enumerate(zip(e_ids, e_lines)):
            i, j = index.get(a), index.get(b)
            if i is None or j is None:
                raise ValueError(f"{path}:{ln}: edge names vertex {a if i is None else b}, "
                                 f"which the file does not define")
            edges.append(Edge(i, j, Z[k], info[k], is_loop=(b != a + 1)))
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
    """Write ``graph`` (optionally with other ``poses`` / ``edges``) as g2o, atomically (temp + os.replace)."""
    from lsw.io.atomic import atomic_write_bytes

    path = Path(path)
    atomic_write_bytes(path, format_g2o(graph, poses, edges).encode("ascii"))
    return path
