"""Initial guesses for pose graph optimisation: chordal relaxation and spanning-tree composition.

Both keep ``fixed_node`` at its given pose (the gauge of the optimiser) and use the measurement
convention of :mod:`lsw.slam.pgo.graph` (``T_ij ≈ T_i⁻¹ T_j``).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from lsw.slam.pgo.graph import PoseGraph


def _project_to_so3_batch(M: np.ndarray) -> np.ndarray:
    """Nearest rotations (M,3,3) (Frobenius), the batched form of lsw.geometry.project_to_so3."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U = U.copy()
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def _solve_reduced(AtWA: sp.spmatrix, rhs: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Solve the normal equations restricted to the unknowns ``keep``; rhs (n, k)."""
    A = sp.csc_matrix(AtWA)[keep][:, keep]
    # Relax=3: relaxed supernodes no larger than a node's 3×3 block (as the solver's 6 for 6×6 blocks; ~1.7×
    # faster on torus3D than SuperLU's default 10, same fill)
    lu = spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                   options={"SymmetricMode": True, "Relax": 3})
    return lu.solve(np.ascontiguousarray(rhs[keep]))


def _edge_weights(Om: np.ndarray, block: slice) -> np.ndarray:
    w = np.trace(Om[:, block, block], axis1=1, axis2=2) / 3.0
    return np.where(w > 0, w, 1.0)


def chordal_initialization(graph: PoseGraph, fixed_node: int = 0, *, edge_arrays=None) -> np.ndarray:
    """Poses (N,4,4): rotations from the chordal relaxation, then translations by linear least squares.

    Rotations: minimise Σ_e w_e ‖R_j − R_i Z_e‖_F² over unconstrained 3×3 matrices with R_fixed given
    (w_e = mean diagonal of Ω_e's rotation block), which splits into three sparse linear problems (one per
    matrix row) sharing one factorisation; each result is projected onto SO(3) (SVD). Translations: with the
    rotations fixed, e_t = Z_Rᵀ(R_iᵀ(t_j − t_i) − z_t) is linear in t; minimise Σ e_tᵀ Ω_tt e_t with
    t_fixed given. ``edge_arrays``: ``graph.edge_arrays()`` if the caller has it already.
    """
    N = graph.num_nodes
    I, J, Z, Om, _ = graph.edge_arrays() if edge_arrays is None else edge_arrays
    E = len(I)
    P0 = graph.poses
    if E == 0:
        return P0.copy()
    r3 = np.arange(3)
    keep = np.ones(3 * N, dtype=bool)
    keep[3 * fixed_node:3 * fixed_node + 3] = False

    # rotations: row k of R_j ≈ (row k of R_i) Z  <=>  x_j − Zᵀ x_i = 0, x_n = (row k of R_n)ᵀ
    wr = _edge_weights(Om, slice(3, 6))
    ZT = Z[:, :3, :3].transpose(0, 2, 1)
    rows = np.concatenate([np.repeat(3 * np.arange(E)[:, None] + r3, 3, axis=1).ravel(),
                           (3 * np.arange(E)[:, None] + r3).ravel()])
    cols = np.concatenate([(3 * I[:, None, None] + 0 * r3[None, :, None] + r3[None, None, :]).ravel(),
                           (3 * J[:, None] + r3).ravel()])
    vals = np.concatenate([(-ZT).ravel(), np.ones(3 * E)])
    A = sp.csr_matrix((vals, (rows, cols)), shape=(3 * E, 3 * N))
    Wr = sp.diags(np.repeat(wr, 3))
    AtW = (A.T @ Wr).tocsr()
    AtWA = (AtW @ A).tocsc()
    X_fixed = np.zeros((3 * N, 3))
    X_fixed[3 * fixed_node:3 * fixed_node + 3] = P0[fixed_node, :3, :3].T  # column k = row k of R_fixed
    rhs = -(AtWA @ X_fixed)
    X = X_fixed.copy()
    X[keep] = _solve_reduced(AtWA, rhs, keep)
    M = X.reshape(N, 3, 3).transpose(0, 2, 1)  # M_n[k, :] = x_n^k
    R = _project_to_so3_batch(M)
    R[fixed_node] = P0[fixed_node, :3, :3]

    # translations: e_t = Z_Rᵀ R_iᵀ (t_j − t_i) − Z_Rᵀ z_t
    Mt = ZT @ R[I].transpose(0, 2, 1)                                      # (E,3,3)
    Wt = Om[:, :3, :3]
    Wt = np.where(np.linalg.eigvalsh(Wt)[:, :1, None] > 0, Wt, np.eye(3) * _edge_weights(Om, slice(0, 3))[:, None, None])
    H_blk = Mt.transpose(0, 2, 1) @ Wt @ Mt                                # (E,3,3)
    c = np.einsum("eab,eb->ea", ZT, Z[:, :3, 3])                           # Z_Rᵀ z_t
    g_blk = np.einsum("eab,eb->ea", Mt.transpose(0, 2, 1) @ Wt, c)         # M ᵀ W c
    br = (3 * I[:, None, None] + r3[None, :, None] + 0 * r3[None, None, :])
    bc_i = (3 * I[:, None, None] + 0 * r3[None, :, None] + r3[None, None, :])
    brj = (3 * J[:, None, None] + r3[None, :, None] + 0 * r3[None, None, :])
    bcj = (3 * J[:, None, None] + 0 * r3[None, :, None] + r3[None, None, :])
    hr = np.concatenate([br.ravel(), brj.ravel(), br.ravel(), brj.ravel()])
    hc = np.concatenate([bc_i.ravel(), bcj.ravel(), bcj.ravel(), bc_i.ravel()])
    hv = np.concatenate([H_blk.ravel(), H_blk.ravel(), -H_blk.ravel(), -H_blk.transpose(0, 2, 1).ravel()])
    H = sp.csc_matrix((hv, (hr, hc)), shape=(3 * N, 3 * N))
    b = np.zeros(3 * N)
    np.add.at(b, (3 * J[:, None] + r3).ravel(), g_blk.ravel())
    np.add.at(b, (3 * I[:, None] + r3).ravel(), -g_blk.ravel())
    t_fixed = np.zeros(3 * N)
    t_fixed[3 * fixed_node:3 * fixed_node + 3] = P0[fixed_node, :3, 3]
    rhs_t = (b - H @ t_fixed)[:, None]
    tt = t_fixed.copy()
    tt[keep] = _solve_reduced(H, rhs_t, keep)[:, 0]
    P = np.tile(np.eye(4), (N, 1, 1))
    P[:, :3, :3] = R
    P[:, :3, 3] = tt.reshape(N, 3)
    P[fixed_node] = P0[fixed_node]
    return P


def spanning_tree_initialization(graph: PoseGraph, fixed_node: int = 0, *, edge_arrays=None) -> np.ndarray:
    """Poses (N,4,4) by composing measurements along a minimum spanning tree from ``fixed_node``.

    Odometry edges cost 1 and loop edges 2, so the tree is the odometry chain where it exists (BFS
    order from the fixed node). Nodes not connected to ``fixed_node`` keep their given poses.
    ``edge_arrays``: ``graph.edge_arrays()`` if the caller has it already.
    """
    import scipy.sparse.csgraph as csgraph  # here only: its import costs ~40 ms that `lsw pgo` need not pay

    N = graph.num_nodes
    I, J, Z, _, loop = graph.edge_arrays() if edge_arrays is None else edge_arrays
    P = graph.poses.copy()
    if len(I) == 0:
        return P
    cost = np.where(loop, 2.0, 1.0)
    # keep the cheapest edge per node pair (csr sums duplicates, so take the minimum explicitly)
    key = np.minimum(I, J) * N + np.maximum(I, J)
    order = np.lexsort((cost, key))
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order][1:] != key[order][:-1]
    sel = order[first]
    Gm = sp.csr_matrix((cost[sel], (I[sel], J[sel])), shape=(N, N))
    tree = csgraph.minimum_spanning_tree(Gm + Gm.T)
    tree = tree + tree.T
    nodes, pred = csgraph.breadth_first_order(tree, fixed_node, directed=False, return_predecessors=True)
    edge_of = {}
    for k in sel:
        edge_of[(int(I[k]), int(J[k]))] = k
    for n in nodes[1:]:
        p = int(pred[n])
        n = int(n)
        if (p, n) in edge_of:
            P[n] = P[p] @ Z[edge_of[(p, n)]]
        else:  # edge stored as (n, p): T_n = T_p Z⁻¹
            Zk = Z[edge_of[(n, p)]]
            Zi = np.eye(4)
            Zi[:3, :3] = Zk[:3, :3].T
            Zi[:3, 3] = -Zk[:3, :3].T @ Zk[:3, 3]
            P[n] = P[p] @ Zi
    return P
