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
Nothing is allocated from declared sizes (g2o has none); arrays are sized by the lines actually read.

Reading and writing are vectorised: the file is tokenised once (``str.split`` over all lines), each record
type's numbers are converted in one ``np.array(..., float64)`` call and the checks run on arrays; the
earliest offending line is reported, with the same messages as a line-by-line reader. Writing formats
each record type with one ``%`` over a repeated line template (floats as ``repr``: shortest round-trip).
"""
from __future__ import annotations

import logging
from itertools import chain, repeat
from pathlib import Path

import numpy as np

from lsw.io.text_file import read_text_file
from lsw.geometry import quat_to_rotmat
from lsw.slam.pgo.graph import Edge, PoseGraph, rotmat_to_quat_b

log = logging.getLogger(__name__)

VERTEX_TAG = "VERTEX_SE3:QUAT"
EDGE_TAG = "EDGE_SE3:QUAT"
_UPPER = np.triu_indices(6)
_MAX_ID = 2**62
_V_TOKENS = 9    # tag id x y z qx qy qz qw
_E_TOKENS = 31   # tag i j x y z qx qy qz qw + 21 information entries


def _to_float_array(toks: np.ndarray, linenos: np.ndarray, path, what) -> np.ndarray:
    """toks: (M,K) object array of str -> (M,K) float64; names the first bad line on failure."""
    try:
        arr = np.array(toks.ravel().tolist(), dtype=np.float64).reshape(toks.shape)
    except ValueError:
        for row, ln in zip(toks.tolist(), linenos.tolist()):
            try:
                [float(t) for t in row]
            except ValueError:
                raise ValueError(f"{path}:{ln}: {what}: non-numeric field") from None
        raise
    if arr.size and not np.isfinite(arr).all():
        k = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{path}:{linenos[k]}: {what}: non-finite number")
    return arr


def _id_problem(tok: str) -> str | None:
    """Why ``tok`` is not a valid vertex id (an integer in 0..2^62), or None."""
    try:
        v = int(tok)
    except ValueError:
        return f"vertex id {tok!r} is not an integer"
    if v < 0 or v > _MAX_ID:
        return f"vertex id {v} out of range"
    return None


def _parse_ids(toks: np.ndarray, linenos: np.ndarray):
    """Vertex ids from an object array of str -> (int64 ids of the rows before the first bad one,
    (lineno, message) of the first bad one or None)."""
    try:
        ids = np.fromiter(map(int, toks), dtype=np.int64, count=len(toks))
        if not ids.size or (ids.min() >= 0 and ids.max() <= _MAX_ID):
            return ids, None
    except (ValueError, OverflowError):
        pass
    for k, (tok, ln) in enumerate(zip(toks.tolist(), linenos.tolist())):  # a bad file: find the first bad id
        problem = _id_problem(tok)
        if problem is not None:
            return np.array([int(t) for t in toks[:k]], dtype=np.int64), (ln, problem)
    raise AssertionError("unreachable")  # pragma: no cover


def _first_duplicate(ids: np.ndarray, linenos: np.ndarray):
    """(lineno, id, first lineno) of the earliest line whose id appeared on an earlier line, or None."""
    if len(ids) < 2:
        return None
    order = np.argsort(ids, kind="stable")  # equal ids stay in file order
    s = ids[order]
    repeat_pos = np.flatnonzero(s[1:] == s[:-1]) + 1
    if not repeat_pos.size:
        return None
    group_start = np.flatnonzero(np.concatenate([[True], s[1:] != s[:-1]]))
    k = int(np.argmin(linenos[order[repeat_pos]]))
    p = repeat_pos[k]
    g = group_start[np.searchsorted(group_start, p, side="right") - 1]
    return int(linenos[order[p]]), int(s[p]), int(linenos[order[g]])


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


def _tokenise(path, max_bytes: int):
    """All whitespace-separated tokens of the file (object array of str) and, per line, the number of tokens
    and the index of its first token. Lines are those of a text-mode read (universal newlines)."""
    text = read_text_file(path, max_bytes, "a g2o pose graph (max_bytes)", encoding="ascii", errors="replace",
                          missing=f"g2o file not found: {path}")
    rows = list(map(str.split, text.split("\n")))
    del text
    n_tok = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    flat = np.empty(int(n_tok.sum()), dtype=object)
    flat[:] = list(chain.from_iterable(rows))
    del rows
    first = np.cumsum(n_tok) - n_tok
    return flat, n_tok, first


def read_g2o(path, max_bytes: int = 1 << 31) -> PoseGraph:
    """Read a 3D g2o file -> PoseGraph (poses (N,4,4), edges, node_ids = sorted original vertex ids).

    Raises FileNotFoundError, or ValueError naming ``path:line`` for malformed lines, unsupported tags,
    duplicate vertices, self-loops and edges that name vertices not in the file; files larger than
    ``max_bytes`` are refused before reading (the parsed tokens take several times the file size).
    Line errors (field counts, ids, duplicates, self-loops, tags) are reported for the earliest bad line;
    then numbers (vertices before edges), then edges naming missing vertices.
    """
    flat, n_tok, first = _tokenise(Path(path), max_bytes)
    has = n_tok > 0
    tag = np.full(len(n_tok), None, dtype=object)
    tag[has] = flat[first[has]]
    is_v, is_e = tag == VERTEX_TAG, tag == EDGE_TAG
    errors = []  # (lineno, message): the earliest line wins; every line before it is valid

    # vertices: field count, id, duplicate id
    vl = np.flatnonzero(is_v)
    bad = vl[n_tok[vl] != _V_TOKENS]
    if bad.size:
        errors.append((int(bad[0]) + 1, f"{VERTEX_TAG} needs 8 fields, got {n_tok[bad[0]] - 1}"))
        vl = vl[vl < bad[0]]
    v_ids, err = _parse_ids(flat[first[vl] + 1], vl + 1)
    if err is not None:
        errors.append(err)
        vl = vl[:len(v_ids)]
    dup = _first_duplicate(v_ids, vl + 1)
    if dup is not None:
        errors.append((dup[0], f"duplicate vertex id {dup[1]} (first on line {dup[2]})"))

    # edges: field count, ids (i before j), self-loop
    el = np.flatnonzero(is_e)
    bad = el[n_tok[el] != _E_TOKENS]
    if bad.size:
        errors.append((int(bad[0]) + 1, f"{EDGE_TAG} needs 30 fields, got {n_tok[bad[0]] - 1}"))
        el = el[el < bad[0]]
    a, err_a = _parse_ids(flat[first[el] + 1], el + 1)
    b, err_b = _parse_ids(flat[first[el] + 2], el + 1)
    n_ok = min(len(a), len(b))
    if n_ok < len(el):  # on one line the first id is checked before the second
        errors.append(err_a if len(a) <= len(b) else err_b)
        el, a, b = el[:n_ok], a[:n_ok], b[:n_ok]
    loops = np.flatnonzero(a == b)
    if loops.size:
        errors.append((int(el[loops[0]]) + 1, f"edge connects vertex {a[loops[0]]} to itself"))

    # other tags: FIX is recorded only (the solver fixes one node itself), comments are skipped
    other = np.flatnonzero(has & ~is_v & ~is_e & (tag != "FIX"))
    if other.size:
        comment = np.fromiter(map(str.startswith, tag[other], repeat("#")), dtype=bool, count=other.size)
        bad = other[~comment]
        if bad.size:
            errors.append((int(bad[0]) + 1, f"unsupported g2o tag {tag[bad[0]]!r} (only {VERTEX_TAG}, "
                                            f"{EDGE_TAG}, FIX)"))
    if errors:
        ln, msg = min(errors)
        raise ValueError(f"{path}:{ln}: {msg}")
    if not vl.size:
        raise ValueError(f"{path}: no {VERTEX_TAG} lines")

    v_lines = vl + 1
    v_vals = _to_float_array(flat[first[vl][:, None] + np.arange(2, _V_TOKENS)], v_lines, path, VERTEX_TAG)
    v_poses = _poses_from_xyzq(v_vals, v_lines, path)
    order = np.argsort(v_ids, kind="stable")
    sorted_ids = v_ids[order]
    poses = v_poses[order]
    edges = []
    if el.size:
        e_lines = el + 1
        e_vals = _to_float_array(flat[first[el][:, None] + np.arange(3, _E_TOKENS)], e_lines, path, EDGE_TAG)
        Z = _poses_from_xyzq(e_vals[:, :7], e_lines, path)
        info = np.zeros((len(el), 6, 6))
        info[:, _UPPER[0], _UPPER[1]] = e_vals[:, 7:]
        info = info + np.triu(info, 1).transpose(0, 2, 1)
        scale = np.maximum(1.0, np.abs(info).max(axis=(1, 2)))
        n_indefinite = int((np.linalg.eigvalsh(info)[:, 0] < -1e-9 * scale).sum())
        if n_indefinite:
            log.warning("%s: %d of %d edge information matrices are indefinite", path, n_indefinite, len(el))
        n = len(sorted_ids)
        I = np.minimum(np.searchsorted(sorted_ids, a), n - 1)
        J = np.minimum(np.searchsorted(sorted_ids, b), n - 1)
        ok_i, ok_j = sorted_ids[I] == a, sorted_ids[J] == b
        missing = np.flatnonzero(~(ok_i & ok_j))
        if missing.size:
            k = int(missing[0])
            raise ValueError(f"{path}:{e_lines[k]}: edge names vertex {a[k] if not ok_i[k] else b[k]}, "
                             f"which the file does not define")
        edges = list(map(Edge, I.tolist(), J.tolist(), Z, info, (b != a + 1).tolist()))
    return PoseGraph(poses, edges, node_ids=sorted_ids.tolist())


def _format_rows(tag: str, id_cols, vals: np.ndarray) -> str:
    """Lines ``tag id... v...`` for (M,) object arrays of id strings and (M,K) floats (repr: shortest
    round-trip text, as ``repr(float(v))`` per value), built with one ``%`` over a repeated line template."""
    m, k = vals.shape
    cells = np.empty((m, len(id_cols) + k), dtype=object)
    for c, col in enumerate(id_cols):
        cells[:, c] = col
    # repr each distinct value once (by bit pattern, so -0.0 and 0.0 stay apart): information entries repeat
    bits, inverse = np.unique(np.ascontiguousarray(vals, dtype=np.float64).view(np.int64), return_inverse=True)
    text = np.empty(len(bits), dtype=object)
    text[:] = list(map(repr, bits.view(np.float64).tolist()))
    cells[:, len(id_cols):] = text[inverse.reshape(m, k)]
    line = tag + " %s" * cells.shape[1] + "\n"
    return (line * m) % tuple(cells.ravel().tolist())


def _xyzq_b(T: np.ndarray) -> np.ndarray:
    """(M,4,4) -> (M,7) x y z qx qy qz qw (w >= 0)."""
    q = rotmat_to_quat_b(T[:, :3, :3])  # w x y z
    return np.concatenate([T[:, :3, 3], q[:, 1:], q[:, :1]], axis=1)


def format_g2o(graph: PoseGraph, poses: np.ndarray | None = None, edges=None) -> str:
    """g2o text of ``graph`` (vertices from ``poses`` if given, edges from ``edges`` if given)."""
    poses = graph.poses if poses is None else np.asarray(poses, dtype=np.float64)
    edges = graph.edges if edges is None else list(edges)
    ids = graph.node_ids if graph.node_ids is not None else list(range(len(poses)))
    if len(ids) != len(poses):
        raise ValueError(f"format_g2o: {len(poses)} poses for {len(ids)} node ids")
    id_str = np.empty(len(ids), dtype=object)
    id_str[:] = [str(int(v)) for v in ids]
    parts = []
    if len(poses):
        parts.append(_format_rows(VERTEX_TAG, [id_str], _xyzq_b(poses.reshape(-1, 4, 4))))
    if edges:
        I = np.fromiter((e.i for e in edges), dtype=np.int64, count=len(edges))
        J = np.fromiter((e.j for e in edges), dtype=np.int64, count=len(edges))
        Z = np.stack([np.asarray(e.T_ij, dtype=np.float64) for e in edges])
        info = np.stack([np.asarray(e.information, dtype=np.float64) for e in edges])
        vals = np.concatenate([_xyzq_b(Z), info[:, _UPPER[0], _UPPER[1]]], axis=1)
        parts.append(_format_rows(EDGE_TAG, [id_str[I], id_str[J]], vals))
    return "".join(parts) or "\n"


def write_g2o(path, graph: PoseGraph, poses: np.ndarray | None = None, edges=None) -> Path:
    """Write ``graph`` (optionally with other ``poses`` / ``edges``) as g2o, atomically (temp + os.replace)."""
    from lsw.io.atomic import atomic_write_bytes

    path = Path(path)
    atomic_write_bytes(path, format_g2o(graph, poses, edges).encode("ascii"))
    return path
