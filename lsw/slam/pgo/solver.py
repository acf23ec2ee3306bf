"""Pose graph optimisation: Levenberg–Marquardt on SE(3) with a sparse direct solve, robust loop edges.

Model (all float64):
- Node i has pose ``T_i = [R_i | t_i]``; edge (i, j, Z, Ω) measures ``Z ≈ T_i⁻¹ T_j``.
- Residual ("θ" convention, translation first): with ``ΔT = Z⁻¹ T_i⁻¹ T_j = [ΔR | Δt]``,
  ``e = (Δt, Log(ΔR))`` — the translation part is ΔT's translation (NOT V⁻¹·t of the SE(3) log),
  the rotation part the rotation vector of ΔR. Evaluated on the reference solutions in
  ../shared/data/g2o/reference this definition reproduces SOURCES.md's θ column to all printed digits
  (e.g. sphere2500 GTSAM 1351.36), whereas the SE(3)-log translation gives 1351.40.
- Objective ``χ² = Σ_e w_e · eᵀ Ω e`` (no ½); ``w_e = 1`` except for the robust solver's loop edges.
  :func:`pose_graph_objective` also evaluates g2o's convention (rotation residual = quaternion vector
  part of ΔR, w ≥ 0) for comparison; the solver minimises the θ objective.
- Update (right perturbation, node frame): ``δ_i = (ρ_i, φ_i)``, ``R_i ← R_i Exp(φ_i)``,
  ``t_i ← t_i + R_i ρ_i``, i.e. ``T_i ← T_i · Exp(δ_i)`` to first order. The Jacobians below are exact
  for this retraction (SO(3) right-Jacobian inverse for the rotation part).
- Normal equations ``(H + λ diag(H)) δ = −g`` over all nodes but ``fixed_node`` are assembled as
  scipy.sparse CSC from (E,6,6) blocks (vectorised, no Python loop over edges), with the node blocks
  in a minimum-degree order computed once on the node graph, and solved by SuperLU (``splu``, symmetric
  mode, no pivoting: a sparse LDLᵀ-like direct solve).

Robust loop edges (line processes, Choi, Zhou & Koltun, CVPR 2015 — as Open3D's global_optimization):
each loop edge has a weight ``l = (μ / (μ + r²))²`` with ``r² = eᵀ Ω e``; odometry edges keep weight 1.
The weights are refreshed from the current residuals at every LM iteration (the joint objective
``Σ l r² + μ(√l − 1)²`` minimised over l gives exactly that l, i.e. the Geman–McClure cost
``Σ μ r²/(μ + r²)`` on loop edges). Then loop edges with ``l < edge_prune_threshold`` are removed and the
graph is re-solved by plain least squares on the kept edges. ``μ`` (``line_process_weight``) defaults to
Open3D's rule: ``preference_loop_closure · max_correspondence_distance² · mean_e Ω_e[2,2]`` — Ω[2,2]
(translation z, translation-first) is Open3D's ``information(5,5)``, the correspondence count for
point-to-point registration information matrices.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from lsw.slam.pgo.graph import PoseGraph
from lsw.slam.pgo.so3_batch import _quat_vec_b, skew_b, so3_exp_b, so3_log_b, so3_right_jacobian_inv_b  # noqa: F401

log = logging.getLogger(__name__)


@dataclass
class PGOResult:
    """poses (N,4,4) optimised; iterations (LM iterations, both stages when robust); objective: final θ-convention χ²
    over the kept edges (weight 1 each); seconds: wall time; edge_weights (E,) line-process weights
    (1 for odometry and for every edge when robust=False); kept (E,) bool, edges that survived pruning.
    ``initial_objective`` is χ² at the start (after initialisation), ``converged`` whether a tolerance
    (not max_iterations) stopped the last LM run."""

    poses: np.ndarray
    iterations: int
    objective: float
    seconds: float
    edge_weights: np.ndarray
    kept: np.ndarray
    initial_objective: float = float("nan")
    converged: bool = False


# ----------------------------------------------------------------------------- residuals

class _Edges:
    """Edge arrays of a graph: I, J (E,), ZRt = Z_Rᵀ (E,3,3), zt (E,3), Om (E,6,6), loop (E,).

    ``arrays``: ``graph.edge_arrays()`` if the caller has it already (it stacks every edge's matrices)."""

    def __init__(self, graph: PoseGraph, mask: np.ndarray | None = None, arrays=None):
        I, J, Z, Om, loop = graph.edge_arrays() if arrays is None else arrays
        if mask is not None:
            I, J, Z, Om, loop = I[mask], J[mask], Z[mask], Om[mask], loop[mask]
        self.I, self.J, self.Om, self.loop = I, J, Om, loop
        self.ZRt = np.ascontiguousarray(Z[:, :3, :3].transpose(0, 2, 1))
        self.zt = Z[:, :3, 3].copy()

    def __len__(self):
        return len(self.I)


def _residuals(R, t, ed: _Edges, jacobians: bool = False):
    """θ residuals e (E,6) and, if asked, Jacobians Ji, Jj (E,6,6) w.r.t. δ_i, δ_j."""
    RiT = R[ed.I].transpose(0, 2, 1)
    dR = RiT @ R[ed.J]                                            # R_iᵀ R_j
    dt = np.einsum("eab,eb->ea", RiT, t[ed.J] - t[ed.I])          # R_iᵀ (t_j − t_i)
    DR = ed.ZRt @ dR
    e = np.empty((len(ed), 6))
    e[:, :3] = np.einsum("eab,eb->ea", ed.ZRt, dt - ed.zt)
    e[:, 3:] = so3_log_b(DR)
    if not jacobians:
        return e
    Jr_inv = so3_right_jacobian_inv_b(e[:, 3:])
    Ji = np.zeros((len(ed), 6, 6))
    Jj = np.zeros((len(ed), 6, 6))
    Ji[:, :3, :3] = -ed.ZRt
    Ji[:, :3, 3:] = ed.ZRt @ skew_b(dt)
    Ji[:, 3:, 3:] = -Jr_inv @ dR.transpose(0, 2, 1)
    Jj[:, :3, :3] = DR
    Jj[:, 3:, 3:] = Jr_inv
    return e, Ji, Jj


def _chi2_per_edge(e, Om):
    return np.einsum("ei,eij,ej->e", e, Om, e)


def pose_graph_objective(graph: PoseGraph, poses: np.ndarray | None = None, convention: str = "theta",
                         mask: np.ndarray | None = None) -> float:
    """χ² = Σ eᵀΩe (no ½) of ``poses`` (default graph.poses) over the edges (or ``mask``-selected ones).

    convention "theta": e = (Δt, Log ΔR) as in the module docstring; "g2o": e = (Δt, qvec(ΔR), w ≥ 0).
    """
    P = graph.poses if poses is None else np.asarray(poses, dtype=np.float64)
    return _objective(P, _Edges(graph, mask), convention)


def _objective(P: np.ndarray, ed: _Edges, convention: str = "theta") -> float:
    if len(ed) == 0:
        return 0.0
    e = _residuals(P[:, :3, :3], P[:, :3, 3], ed)
    if convention == "g2o":
        RiT = P[ed.I, :3, :3].transpose(0, 2, 1)
        e[:, 3:] = _quat_vec_b(ed.ZRt @ RiT @ P[ed.J, :3, :3])
    elif convention != "theta":
        raise ValueError(f"pose_graph_objective: convention must be 'theta' or 'g2o', got {convention!r}")
    return float(_chi2_per_edge(e, ed.Om).sum())


# ----------------------------------------------------------------------------- sparse system

class _SparsePattern:
    """CSC structure of the reduced Hessian (fixed node removed) and the scatter map of edge blocks.

    Built at the 6×6-block level (np.unique over ~4E block keys), then expanded: entry (r, s) of the m-th
    block of block-column b sits at ``36·first_block(b) + 6·n_blocks(b)·s + 6·m + r`` in CSC order.
    """

    def __init__(self, n_nodes: int, I: np.ndarray, J: np.ndarray, fixed: int):
        var = np.arange(n_nodes) - (np.arange(n_nodes) > fixed)
        var[fixed] = -1
        nb_tot = n_nodes - 1
        var[var >= 0] = _node_ordering(nb_tot, var[I], var[J])[var[var >= 0]]
        self.var = var  # node -> block index in the fill-reducing order (−1: fixed)
        self.n = 6 * nb_tot
        vi, vj = var[I], var[J]
        self.vi, self.vj = vi, vj
        self.sel, br, bc = [], [], []
        for va, vb in ((vi, vi), (vi, vj), (vj, vi), (vj, vj)):   # block order: ii, ij, ji, jj
            ok = (va >= 0) & (vb >= 0)
            self.sel.append(ok)
            br.append(va[ok])
            bc.append(vb[ok])
        diag = np.arange(nb_tot)
        br = np.concatenate(br + [diag]).astype(np.int64)
        bc = np.concatenate(bc + [diag]).astype(np.int64)
        ukey, inv = np.unique(bc * max(nb_tot, 1) + br, return_inverse=True)
        ub_c, ub_r = ukey // max(nb_tot, 1), ukey % max(nb_tot, 1)
        nb = np.bincount(ub_c, minlength=nb_tot)
        bs = np.concatenate([[0], np.cumsum(nb)])
        m = np.arange(len(ukey)) - bs[ub_c]
        base = 36 * bs[ub_c] + 6 * m                      # (U,)
        stride = 6 * nb[ub_c]                             # (U,)
        r6 = np.arange(6)
        pos = base[:, None, None] + stride[:, None, None] * r6[None, None, :] + r6[None, :, None]  # [k, r, s]
        self.nnz = 36 * len(ukey)
        indices = np.empty(self.nnz, dtype=np.int32)
        indices[pos.ravel()] = np.broadcast_to(6 * ub_r[:, None, None] + r6[None, :, None], pos.shape).ravel()
        self.indices = indices
        col_start = 36 * bs[:-1][:, None] + 6 * nb[:, None] * r6[None, :]   # (nb_tot, 6)
        self.indptr = np.concatenate([col_start.ravel(), [self.nnz]]).astype(np.int32)
        n_edge_blocks = len(br) - nb_tot
        self.scatter = pos[inv[:n_edge_blocks]].reshape(-1)   # (C*36,) entry index per block value
        dk = inv[n_edge_blocks:]
        self.diag_pos = (base[dk][:, None] + (stride[dk][:, None] + 1) * r6[None, :]).ravel()

    def assemble(self, Hii, Hij, Hjj, gi, gj):
        """Scatter blocks (E,6,6) and gradients (E,6) -> (CSC data of H without damping, g)."""
        blocks = (Hii, Hij, Hij.transpose(0, 2, 1), Hjj)
        vals = np.concatenate([b[s].reshape(-1) for b, s in zip(blocks, self.sel)])
        data = np.bincount(self.scatter, weights=vals, minlength=self.nnz)
        g = np.zeros(self.n)
        for vv, gg in ((self.vi, gi), (self.vj, gj)):
            ok = vv >= 0
            idx = (6 * vv[ok])[:, None] + np.arange(6)
            g += np.bincount(idx.ravel(), weights=gg[ok].ravel(), minlength=self.n)
        return data, g


def _node_ordering(n: int, vi: np.ndarray, vj: np.ndarray) -> np.ndarray:
    """Fill-reducing order of the n free nodes: new block index of each node (minimum degree on the node graph).

    Computed once per pattern on the N×N node graph (SuperLU's MMD on AᵀA+A of a diagonally dominant
    Laplacian), so the 6N×6N factorisations run with the natural order: ~25% faster than letting splu
    order the scalar matrix each iteration, with the same fill.
    """
    ok = (vi >= 0) & (vj >= 0) & (vi != vj)
    if n <= 1 or not ok.any():
        return np.arange(n)
    A = sp.csr_matrix((np.ones(int(ok.sum())), (vi[ok], vj[ok])), shape=(n, n))
    A = ((A + A.T) > 0).astype(np.float64)
    L = sp.diags(np.asarray(A.sum(axis=1)).ravel() + 1.0) - A
    lu = spla.splu(sp.csc_matrix(L), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                   options={"SymmetricMode": True})
    return np.asarray(lu.perm_c, dtype=np.int64)


# SuperLU's relaxed supernodes (etree subtrees of fewer than ``Relax`` columns, default 10) must not be larger
# than a 6-column node block: with the default, a leaf block plus part of its parent's block forms one, which
# splits the parent's natural supernode (torus3D: 1.4 s per factorisation instead of 0.6 s, same fill).
# Keep Relax <= 10 and leave PanelSize at its default: SuperLU sizes a statistics array by its built-in
# defaults (20, 10), and a larger PanelSize writes past it.
_SUPERLU_OPTIONS = {"SymmetricMode": True, "Relax": 6}


def _solve(pattern: _SparsePattern, data: np.ndarray, rhs: np.ndarray):
    """(x, factorisation) of the system with CSC ``data``, or None if it is singular/non-finite."""
    A = sp.csc_matrix((data, pattern.indices, pattern.indptr), shape=(pattern.n, pattern.n))
    try:
        lu = spla.splu(A, permc_spec="NATURAL", diag_pivot_thresh=0.0, options=_SUPERLU_OPTIONS)
    except RuntimeError:  # exactly singular
        return None
    x = lu.solve(rhs)
    return (x, lu) if np.all(np.isfinite(x)) else None


def _apply_update(R, t, delta_full):
    """R_i ← R_i Exp(φ_i), t_i ← t_i + R_i ρ_i for δ (N,6)."""
    t_new = t + np.einsum("nab,nb->na", R, delta_full[:, :3])
    R_new = R @ so3_exp_b(delta_full[:, 3:])
    return R_new, t_new


def _lm(R, t, ed: _Edges, fixed: int, max_iterations: int, mu: float | None,
        rel_tol: float, step_tol: float, lambda_init: float):
    """Levenberg–Marquardt; ``mu`` not None turns on line-process weights for loop edges.

    Returns (R, t, iterations, converged, weights (E,)).
    """
    N = R.shape[0]
    pattern = _SparsePattern(N, ed.I, ed.J, fixed)
    var = pattern.var
    free = var >= 0

    def cost_and_weights(r2):
        w = np.ones_like(r2)
        if mu is None:
            return float(r2.sum()), w
        loop = ed.loop
        w[loop] = (mu / (mu + r2[loop])) ** 2
        c = r2.copy()
        c[loop] = mu * r2[loop] / (mu + r2[loop])  # Geman–McClure = min_l l r² + μ(√l − 1)²
        return float(c.sum()), w

    def _trial(R, t, step):
        delta = np.zeros((N, 6))
        delta[free] = step.reshape(-1, 6)[var[free]]
        R_new, t_new = _apply_update(R, t, delta)
        F_new, w_new = cost_and_weights(_chi2_per_edge(_residuals(R_new, t_new, ed), ed.Om))
        return R_new, t_new, F_new, w_new

    e, Ji, Jj = _residuals(R, t, ed, jacobians=True)
    F, w = cost_and_weights(_chi2_per_edge(e, ed.Om))
    lu_prev, chord_run = None, 0  # last factorisation (of H + λD) and chord steps taken with it
    last_rel_decrease = 1.0
    lam, nu = 0.0, 2.0  # try Gauss–Newton first; λ = lambda_init·ν^k after a rejected step
    iterations, converged = 0, False
    while iterations < max_iterations:
        iterations += 1
        W = w[:, None, None] * ed.Om
        JiTW = Ji.transpose(0, 2, 1) @ W
        JjTW = Jj.transpose(0, 2, 1) @ W
        data, g = pattern.assemble(JiTW @ Ji, JiTW @ Jj, JjTW @ Jj,
                                   np.einsum("eab,eb->ea", JiTW, e), np.einsum("eab,eb->ea", JjTW, e))
        D = np.maximum(data[pattern.diag_pos], 1e-12)
        if np.abs(g).max() < 1e-12:
            converged = True
            break
        accepted = False
        if lu_prev is not None and lam == 0.0 and chord_run < 3 and last_rel_decrease < 1e-2:
            # chord step: near the optimum H changes little, so reuse the last factorisation; keep the step
            # only if this iteration's quadratic model agrees (ρ > 0.5), else factorise afresh below
            step = lu_prev.solve(-g)
            H = sp.csc_matrix((data, pattern.indices, pattern.indptr), shape=(pattern.n, pattern.n))
            pred = float(-2.0 * g @ step - step @ (H @ step))
            R_new, t_new, F_new, w_new = _trial(R, t, step)
            rho = (F - F_new) / pred if pred > 0 else -1.0
            if rho > 0.5 and np.isfinite(F_new):
                accepted = True
                chord_run += 1
        for _ in range(0 if accepted else 12):
            damped = data.copy()
            damped[pattern.diag_pos] += lam * D
            solved = _solve(pattern, damped, -g)
            if solved is None:
                lam, nu = max(lam * nu, lambda_init), nu * 2.0
                continue
            step, lu_prev = solved
            chord_run = 0
            pred = float(-g @ step + lam * (step * D) @ step)
            R_new, t_new, F_new, w_new = _trial(R, t, step)
            if pred < rel_tol * F:  # the local model predicts no meaningful decrease: converged
                if np.isfinite(F_new) and F_new <= F:
                    R, t, F, w = R_new, t_new, F_new, w_new
                converged = True
                break
            rho = (F - F_new) / pred
            if rho > 0 and np.isfinite(F_new):
                accepted = True
                break
            lam, nu = max(lam * nu, lambda_init), nu * 2.0
        if converged:
            break
        if not accepted:
            converged = True  # no decrease found after repeated damping: a (local) minimum to precision
            break
        lam *= max(0.1, 1.0 - (2.0 * rho - 1.0) ** 3)
        if lam < 1e-3 * lambda_init:
            lam = 0.0  # plain Gauss–Newton while it keeps working
        nu = 2.0
        small_step = np.linalg.norm(step) < step_tol * (np.linalg.norm(t) + step_tol)
        small_decrease = (F - F_new) < rel_tol * F
        last_rel_decrease = (F - F_new) / max(F, 1e-300)
        R, t, F, w = R_new, t_new, F_new, w_new
        log.debug("LM it %d: cost %.9g lambda %.3g", iterations, F, lam)
        if small_step or small_decrease:
            converged = True
            break
        e, Ji, Jj = _residuals(R, t, ed, jacobians=True)
    return R, t, iterations, converged, w


def _component_labels(N: int, I: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Connected components of the undirected graph (N nodes, edges I-J): each node's smallest member id.

    Vectorised union–find (scipy.sparse.csgraph would cost ~40 ms of import): hook the larger root of every
    edge whose ends differ onto the smaller, then jump pointers to the roots; repeat until no edge differs.
    Pointers only decrease, so there are no cycles; an odometry chain takes one round.
    """
    parent = np.arange(N)
    while True:
        pi, pj = parent[I], parent[J]
        diff = pi != pj
        if not diff.any():
            return parent
        np.minimum.at(parent, np.maximum(pi[diff], pj[diff]), np.minimum(pi[diff], pj[diff]))
        while True:
            jumped = parent[parent]
            if np.array_equal(jumped, parent):
                break
            parent = jumped


def _warn_if_disconnected(N: int, I: np.ndarray, J: np.ndarray, fixed_node: int) -> None:
    """Nodes not connected to the fixed node have no gauge: LM damping keeps them near their start."""
    labels = _component_labels(N, I, J)
    n_comp = int(np.count_nonzero(labels == np.arange(N)))
    if n_comp > 1:
        n_off = int((labels != labels[fixed_node]).sum())
        log.warning("pose graph has %d connected components: %d nodes are not connected to fixed node %d",
                    n_comp, n_off, fixed_node)


def line_process_weight(graph: PoseGraph, max_correspondence_distance: float = 0.03,
                        preference_loop_closure: float = 1.0) -> float:
    """Open3D's μ: preference · d_max² · mean over all edges of Ω[2,2] (translation z, translation-first)."""
    if not graph.edges:
        return 0.0
    mean_n = float(np.mean([e.information[2, 2] for e in graph.edges]))
    return preference_loop_closure * max_correspondence_distance**2 * mean_n


def optimize_pose_graph(graph: PoseGraph, robust: bool = False, fixed_node: int = 0, max_iterations: int = 100,
                        init: str = "file", *, mu: float | None = None, max_correspondence_distance: float = 0.03,
                        preference_loop_closure: float = 1.0, edge_prune_threshold: float = 0.25,
                        rel_tol: float = 1e-6, step_tol: float = 1e-10, lambda_init: float = 1e-5,
                        validate: bool = True) -> PGOResult:
    """Optimise the node poses of ``graph`` (not modified) and return a :class:`PGOResult`.

    robust: line processes on loop edges (``is_loop``), then prune ``l < edge_prune_threshold`` and re-solve
    the kept edges by plain least squares; ``mu`` overrides :func:`line_process_weight`.
    fixed_node: its pose stays as given (gauge). init: "file" (graph.poses), "chordal" (chordal rotation
    relaxation + linear translations, :func:`lsw.slam.pgo.initialisation.chordal_initialization`) or "tree"
    (compose measurements along a spanning tree that prefers odometry edges).
    Termination of each LM run: relative cost decrease < rel_tol, predicted decrease < rel_tol·cost,
    |δ| < step_tol·(|t| + step_tol), or max_iterations (robust=True: this budget applies to the
    line-process run and to the re-solve each; ``iterations`` reports their sum).
    """
    t0 = time.perf_counter()
    arrays = graph.validated_edge_arrays() if validate else graph.edge_arrays()  # stacked once, used below
    N = graph.num_nodes
    if not (0 <= fixed_node < N):
        raise ValueError(f"optimize_pose_graph: fixed_node {fixed_node} not in 0..{N - 1}")
    if max_iterations < 0:
        raise ValueError(f"optimize_pose_graph: max_iterations must be >= 0, got {max_iterations}")
    E = len(graph.edges)
    if E:
        _warn_if_disconnected(N, arrays[0], arrays[1], fixed_node)
    from lsw.slam.pgo import initialisation as pgo_init
    if init == "file":
        P = graph.poses.copy()
    elif init == "chordal":
        P = pgo_init.chordal_initialization(graph, fixed_node, edge_arrays=arrays)
    elif init in ("tree", "spanning_tree"):
        P = pgo_init.spanning_tree_initialization(graph, fixed_node, edge_arrays=arrays)
    else:
        raise ValueError(f"optimize_pose_graph: init must be 'file', 'chordal' or 'tree', got {init!r}")
    R, t = P[:, :3, :3].copy(), P[:, :3, 3].copy()
    weights = np.ones(E)
    kept = np.ones(E, dtype=bool)
    ed_all = _Edges(graph, arrays=arrays)
    initial = float(_chi2_per_edge(_residuals(R, t, ed_all), ed_all.Om).sum()) if E else 0.0
    iterations, converged = 0, True
    if E and max_iterations > 0:
        if robust and ed_all.loop.any():
            mu_used = line_process_weight(graph, max_correspondence_distance, preference_loop_closure) \
                if mu is None else float(mu)
            if mu_used <= 0:
                raise ValueError(f"optimize_pose_graph: line-process weight mu must be > 0, got {mu_used}")
            R, t, it1, converged, weights = _lm(R, t, ed_all, fixed_node, max_iterations, mu_used,
                                                 rel_tol, step_tol, lambda_init)
            iterations += it1
            kept = ~ed_all.loop | (weights >= edge_prune_threshold)
            log.info("line processes (mu=%.4g): kept %d of %d loop edges", mu_used,
                     int((kept & ed_all.loop).sum()), int(ed_all.loop.sum()))
        ed = ed_all if kept.all() else _Edges(graph, kept, arrays)
        R, t, it2, converged, _ = _lm(R, t, ed, fixed_node, max_iterations, None, rel_tol, step_tol, lambda_init)
        iterations += it2
    P = np.tile(np.eye(4), (N, 1, 1))
    P[:, :3, :3] = R
    P[:, :3, 3] = t
    objective = _objective(P, ed_all if kept.all() else _Edges(graph, kept, arrays)) if E else 0.0
    return PGOResult(P, iterations, objective, time.perf_counter() - t0, weights, kept, initial, converged)
