"""NumPy parts of 3DGS registration (LoopSplat §3.2): keyframe-pair selection by descriptor similarity,
weighted chordal fusion of the per-view estimates, and the information matrix from Gaussian-centre
correspondences. Frames and conventions as in :mod:`lsw.slam.loop.registration.register`."""
from __future__ import annotations

import numpy as np

from lsw.geometry import invert_pose, project_to_so3, skew


def fuse_estimates(Ts, residuals, directions) -> np.ndarray:
    """Fuse 2k relative-pose estimates into one T_P→Q (4,4) float64.

    Ts (n,4,4): estimates; directions (n,): +1 / 'PQ' for a P→Q estimate, −1 / 'QP' for a Q→P one
    (inverted here); residuals (n,): ε > 0, weights 1/ε (non-finite or non-positive ε: weight 0).
    Rotation: argmin_R Σ wᵢ‖R − Rᵢ‖²_F = SO(3) projection of Σ wᵢRᵢ; translation: Σ wᵢtᵢ / Σ wᵢ of
    the P→Q translations. Raises ValueError if no estimate has a positive weight."""
    Ts = np.asarray(Ts, dtype=np.float64)
    eps = np.asarray(residuals, dtype=np.float64).reshape(-1)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4):
        raise ValueError(f"fuse_estimates: Ts must have shape (n,4,4), got {Ts.shape}")
    if len(eps) != len(Ts) or len(directions) != len(Ts):
        raise ValueError(f"fuse_estimates: {len(Ts)} estimates, {len(eps)} residuals, "
                         f"{len(directions)} directions")
    Tpq = np.empty_like(Ts)
    for n, (T, d) in enumerate(zip(Ts, directions)):
        Tpq[n] = T if _is_pq(d) else (invert_pose(T) if np.all(np.isfinite(T)) else T)
    ok = np.isfinite(eps) & (eps > 0) & np.all(np.isfinite(Tpq.reshape(len(Tpq), -1)), axis=1)
    w = np.zeros(len(Ts))
    w[ok] = 1.0 / np.maximum(eps[ok], 1e-12)
    if w.sum() <= 0:
        raise ValueError("fuse_estimates: no estimate with a finite positive residual")
    w /= w.sum()
    M = np.einsum("n,nij->ij", w, np.where(ok[:, None, None], Tpq[:, :3, :3], 0.0))
    T = np.eye(4)
    T[:3, :3] = project_to_so3(M)
    T[:3, 3] = np.einsum("n,ni->i", w, np.where(ok[:, None], Tpq[:, :3, 3], 0.0))
    return T


def _is_pq(d) -> bool:
    if isinstance(d, str) and d.upper() in ("PQ", "QP"):
        return d.upper() == "PQ"
    if not isinstance(d, str):
        try:
            v = float(d)
        except (TypeError, ValueError):
            v = 0.0
        if v in (1.0, -1.0):
            return v > 0
    raise ValueError(f"fuse_estimates: direction {d!r} must be +1/'PQ' (P→Q) or -1/'QP' (Q→P)")


def information_matrix(points_P, points_Q, T_PQ, max_distance: float, frame: str = "P",
                       max_points: int = 0, seed: int = 0, tree_Q=None) -> tuple[np.ndarray, int]:
    """Information (6,6) float64, translation first, and the correspondence count.

    points_P (N,3) in P's frame, points_Q (M,3) in Q's frame; each P point is moved by T_PQ and
    paired with its nearest Q point if that lies within ``max_distance`` (m). I = Σ GᵀG with
    G = [I₃ | −[x]×] (3×6), the linearisation of x ↦ Exp(δ)·x at δ = 0, δ = (ρ, φ). x is the P point
    in P's frame (``frame="P"``: for Edge(i=Q, j=P, T_PQ), whose residual perturbs T_PQ on the right)
    or the matched Q point in Q's frame (``frame="Q"``, Open3D's choice: for Edge(i=P, j=Q, T_PQ⁻¹)).
    ``max_points`` > 0 subsamples P (fixed seed) and scales I by N / max_points (the count stays
    that of the subsample). ``tree_Q``: a prebuilt scipy cKDTree of points_Q (e.g. Submap.centre_tree())."""
    from scipy.spatial import cKDTree  # noqa: PLC0415 (scipy is a core dependency; import on use)

    P = np.asarray(points_P, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(points_Q, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(T_PQ, dtype=np.float64)
    if frame not in ("P", "Q"):
        raise ValueError(f"information_matrix: frame must be 'P' or 'Q', got {frame!r}")
    if not (max_distance > 0):
        raise ValueError(f"information_matrix: max_distance must be > 0, got {max_distance}")
    if len(P) == 0 or len(Q) == 0:
        return np.zeros((6, 6)), 0
    scale = 1.0
    if max_points and len(P) > max_points:
        idx = np.random.default_rng(seed).choice(len(P), size=int(max_points), replace=False)
        scale = len(P) / float(max_points)
        P = P[idx]
    Pq = P @ T[:3, :3].T + T[:3, 3]
    tree = tree_Q if tree_Q is not None else cKDTree(Q)
    if tree.n != len(Q):
        raise ValueError(f"information_matrix: tree_Q holds {tree.n} points, points_Q has {len(Q)}")
    dist, nn = tree.query(Pq, k=1, distance_upper_bound=float(max_distance), workers=-1)
    good = np.isfinite(dist)
    n = int(good.sum())
    if n == 0:
        return np.zeros((6, 6)), 0
    x = P[good] if frame == "P" else Q[nn[good]]
    # Σ GᵀG with G = [I | −[x]×]: blocks [[n I, −Σ[x]×], [Σ[x]×, −Σ[x]×[x]×]]
    sx = x.sum(axis=0)
    xxT = x.T @ x
    info = np.zeros((6, 6))
    info[:3, :3] = n * np.eye(3)
    info[:3, 3:] = -skew(sx)
    info[3:, :3] = skew(sx)
    info[3:, 3:] = np.trace(xxT) * np.eye(3) - xxT      # −Σ[x]×[x]× = Σ(|x|² I − x xᵀ)
    return info * scale, n


def select_keyframe_pairs(desc_P, desc_Q, c2w_P, c2w_Q, k: int = 2,
                          rotation_weight: float = 0.5) -> list:
    """Top-k keyframe pairs [(a in P, b in Q, score)], best first.

    With descriptors (K,D) for both: score = cosine similarity. Otherwise: score = −(‖t_a − t_b‖ +
    rotation_weight·angle(R_a, R_b)) of the poses c2w_P (Kp,4,4), c2w_Q (Kq,4,4) — give both in one
    frame. Greedy: pairs whose keyframes are both unused first, then the best remaining pairs."""
    c2w_P = np.asarray(c2w_P, dtype=np.float64).reshape(-1, 4, 4)
    c2w_Q = np.asarray(c2w_Q, dtype=np.float64).reshape(-1, 4, 4)
    nP, nQ = len(c2w_P), len(c2w_Q)
    if nP == 0 or nQ == 0:
        raise ValueError(f"select_keyframe_pairs: a submap has no keyframes (P {nP}, Q {nQ})")
    if desc_P is not None and desc_Q is not None:
        dP = np.asarray(desc_P, dtype=np.float64)
        dQ = np.asarray(desc_Q, dtype=np.float64)
        if dP.ndim != 2 or dQ.ndim != 2 or dP.shape[1] != dQ.shape[1] or len(dP) != nP or len(dQ) != nQ:
            raise ValueError(f"select_keyframe_pairs: descriptors {dP.shape} / {dQ.shape} do not match "
                             f"{nP} / {nQ} keyframes")
        dP = dP / np.maximum(np.linalg.norm(dP, axis=1, keepdims=True), 1e-12)
        dQ = dQ / np.maximum(np.linalg.norm(dQ, axis=1, keepdims=True), 1e-12)
        S = dP @ dQ.T
    else:
        dt = np.linalg.norm(c2w_P[:, None, :3, 3] - c2w_Q[None, :, :3, 3], axis=-1)
        Rrel = np.einsum("aji,bjk->abik", c2w_P[:, :3, :3], c2w_Q[:, :3, :3])
        cos = np.clip((np.trace(Rrel, axis1=2, axis2=3) - 1.0) * 0.5, -1.0, 1.0)
        S = -(dt + rotation_weight * np.arccos(cos))
    S = np.where(np.isfinite(S), S, -np.inf)
    order = np.argsort(-S, axis=None, kind="stable")
    pairs, usedP, usedQ, taken = [], set(), set(), set()
    for flat in order:
        a, b = divmod(int(flat), nQ)
        if a not in usedP and b not in usedQ:
            pairs.append((a, b, float(S[a, b])))
            usedP.add(a)
            usedQ.add(b)
            taken.add(int(flat))
            if len(pairs) == k:
                return pairs
    for flat in order:  # fewer distinct keyframes than k: allow reuse
        if len(pairs) == k:
            break
        if int(flat) not in taken:
            a, b = divmod(int(flat), nQ)
            pairs.append((a, b, float(S[a, b])))
    return pairs
