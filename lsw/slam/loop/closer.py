"""Loop closure over finished submaps: detect → register → pose graph → PGO → corrections (paper §3.3).

Frames and the pose graph (the convention of lsw.slam.submap / lsw.slam.loop.registration.register):
- Every submap's geometry stays in its submap-local frame = the front end's tracking frame, one
  continuous (drifting) odometry frame. ``Submap.T_correction`` (world ← local) is the correction:
  ``c2w_world = T_correction · c2w_local``.
- Nodes are the absolute corrections ``C_i = T_correction_i`` (node 0 fixed). A PGO starts from the
  current corrections (``init="file"``) and its result *replaces* them, so corrections compose across
  repeated PGOs without re-registering old loops: every measurement is kept in local frames, which
  never change.
- Odometry edge between consecutive submaps: ``Edge(i, i+1, I)`` — consecutive submaps share the local
  frame (the paper: odometry edges initialised with identity). Information: Σ GᵀG over Gaussian-centre
  correspondences (newer submap's centres within ``odometry_correspondence_distance`` of the older's,
  in the newer submap's frame — the PGO residual perturbs node j on the right; see
  ``lsw.slam.loop.registration.register.information_matrix``); fewer than ``odometry_min_correspondences`` → the
  fixed default ``odometry_fallback_information · I₆`` (≈ 1 cm / 0.6° standard deviation at 1e4).
- Loop edge of registration P → Q (P the newer submap): ``x_Q = T_PQ x_P`` in local coordinates. A
  consistent correction pair maps a point to the same world point, ``C_P x_P = C_Q T_PQ x_P``, so
  ``C_Q⁻¹ C_P = T_PQ`` — with lsw.slam.pgo.solver's ``Z ≈ T_i⁻¹ T_j`` that is ``Edge(i=Q, j=P, T_ij=T_PQ,
  is_loop=True)``.
After a PGO each finished submap's ``T_correction`` is set to its node (and returned in
``LoopClosureReport.corrections``); the caller gives the active submap the newest finished submap's
correction (it is continuous with it). :func:`apply_correction` bakes a correction into a submap's
geometry (keyframe poses, Gaussian means and rotations) for consumers that want world coordinates.

Online mode (``online=True``): every finished submap is matched against all earlier ones and a PGO
runs when it added a new loop edge. Offline: ``on_submap_finished`` only records; ``finalize()``
detects over all pairs and runs one PGO at the end.
"""
from __future__ import annotations

import inspect
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from lsw.config import Config, LoopClosureConfig
from lsw.geometry import check_rigid, invert_pose
from lsw.slam.submap import transform_gaussians

log = logging.getLogger(__name__)


@dataclass
class LoopCandidate:
    """A detected pair: ``query`` (newer submap id, P) and ``match`` (earlier id, Q)."""
    query: int
    match: int
    s_cross: float
    threshold: float
    overlap: float = float("nan")
    accepted: bool = False                # passed the overlap test (registration attempted)
    registered: bool = False              # registration succeeded → loop edge added
    message: str = ""


@dataclass
class LoopEdgeRecord:
    P: int                                # submap ids (P newer, Q earlier)
    Q: int
    T_PQ: np.ndarray                      # P-local → Q-local
    information: np.ndarray
    residual: float
    kept: bool = True                     # survived the latest robust PGO


@dataclass
class LoopClosureReport:
    """What one call of the loop closer did.

    corrections: {submap id: (4,4) absolute world ← local correction} for every finished submap,
    present only when a PGO ran (the caller sets ``T_correction`` from it); increments: the same as
    C_new · C_old⁻¹ (world-frame change, e.g. for baking with :func:`apply_correction`);
    newest_correction: the newest finished submap's absolute correction (give it to the active one)."""
    submap_id: int
    candidates: list = field(default_factory=list)
    pgo_ran: bool = False
    pgo: object = None                    # lsw.slam.pgo.solver.PGOResult
    corrections: dict = field(default_factory=dict)
    increments: dict = field(default_factory=dict)
    newest_correction: np.ndarray = field(default_factory=lambda: np.eye(4))
    num_loop_edges: int = 0
    num_loop_edges_kept: int = 0
    seconds: dict = field(default_factory=dict)

    def summary(self) -> str:
        acc = sum(c.registered for c in self.candidates)
        s = (f"submap {self.submap_id}: {len(self.candidates)} candidates, {acc} new loop edges, "
             f"{self.num_loop_edges_kept}/{self.num_loop_edges} loop edges kept")
        if self.pgo_ran and self.pgo is not None:
            s += f", PGO {self.pgo.iterations} it, objective {self.pgo.objective:.4g}"
        return s


# ------------------------------------------------------------------------------- corrections

def apply_correction(submap, T: np.ndarray) -> None:
    """Bake the rigid world-frame transform ``T`` (4,4) into a submap's geometry, in place:
    keyframe poses ``c2w ← T·c2w`` (and ``first_c2w``), Gaussian means ``R μ + t``, quaternions
    ``q_R ⊗ q`` (so covariances become R Σ Rᵀ); scales, opacities and colours are unchanged.
    Works for finished (dict of numpy) and active (lsw.kernels.Gaussians, updated on its device)
    submaps. ``T_correction`` is left as it is: T acts on the stored (local) coordinates."""
    T = check_rigid(T, "apply_correction: T")
    submap.keyframe_c2w = [T @ np.asarray(c, np.float64) for c in submap.keyframe_c2w]
    if getattr(submap, "first_c2w", None) is not None:
        submap.first_c2w = T @ np.asarray(submap.first_c2w, np.float64)
    g = submap.gaussians
    if g is None:
        return
    moved = transform_gaussians(g if isinstance(g, dict) else {"means": g.means.numpy(), "quats": g.quats.numpy()}, T)
    if isinstance(g, dict):
        g["means"], g["quats"] = moved["means"], moved["quats"]
    else:
        g.means.assign(moved["means"])
        g.quats.assign(moved["quats"])


# ------------------------------------------------------------------------------- the closer

class LoopCloser:
    """Holds the finished submaps, odometry and loop edges; runs detection, registration and PGO.

    ``config``: the global lsw Config (uses ``config.loop.closure``, ``config.loop.registration``,
    ``config.loop.enabled``) or a :class:`LoopClosureConfig`. ``intrinsics``: the tracked camera's
    Intrinsics (registration renders keyframes with it). ``register_fn(P, Q, intrinsics, config[,
    device=])`` → RegistrationResult and ``pgo_fn(graph, robust=, fixed_node=, max_iterations=, init=,
    ...)`` → PGOResult are injectable (defaults: lsw.slam.loop.registration.register.register_submaps,
    lsw.slam.pgo.solver.optimize_pose_graph).
    """

    def __init__(self, config=None, intrinsics=None, device=None, *, register_fn=None, pgo_fn=None,
                 registration_config=None, recognizer=None):
        self.enabled = True
        if config is None:
            config = LoopClosureConfig()
        if isinstance(config, Config):
            self.enabled = config.loop.enabled
            if registration_config is None:
                registration_config = config.loop.registration
            config = config.loop.closure
        if not isinstance(config, LoopClosureConfig):
            raise TypeError(f"LoopCloser: config must be a lsw.config.Config or LoopClosureConfig, "
                            f"got {type(config).__name__}")
        self.cfg: LoopClosureConfig = config
        for name, value, ok in (
                ("cross_statistic", config.cross_statistic, config.cross_statistic in ("max", "percentile")),
                ("overlap_method", config.overlap_method, config.overlap_method in ("coverage", "reciprocal")),
                ("min_interval", config.min_interval, config.min_interval >= 1),
                ("overlap_tau", config.overlap_tau, config.overlap_tau > 0),
                ("self_similarity_percentile", config.self_similarity_percentile,
                 0 <= config.self_similarity_percentile <= 100)):
            if not ok:
                raise ValueError(f"loop closure config: bad {name} = {value!r}")
        self.intrinsics = intrinsics
        self.device = device
        self.registration_config = registration_config
        self._register_fn = register_fn
        self._pgo_fn = pgo_fn
        if recognizer is None:
            from lsw.slam.loop.detection import PlaceRecognizer
            recognizer = PlaceRecognizer(config)
        self.recognizer = recognizer
        self.submaps: list = []
        self._node: dict[int, int] = {}            # submap id → node index
        self.odometry_edges: list = []             # lsw.slam.pgo.graph.Edge (node indices)
        self.loop_edges: list[LoopEdgeRecord] = []
        self._tried: set = set()                   # (P id, Q id) pairs already examined
        self.reports: list[LoopClosureReport] = []
        self.pgo_count = 0

    # ----------------------------------------------------------------------------- injection
    def _register(self, P, Q):
        fn = self._register_fn
        if fn is None:
            from lsw.slam.loop.registration.register import register_submaps
            fn = self._register_fn = register_submaps
        try:
            takes_device = "device" in inspect.signature(fn).parameters
        except (TypeError, ValueError):
            takes_device = False
        if takes_device:
            return fn(P, Q, self.intrinsics, self.registration_config, device=self.device)
        return fn(P, Q, self.intrinsics, self.registration_config)

    def _optimize(self, graph):
        fn = self._pgo_fn
        if fn is None:
            from lsw.slam.pgo.solver import optimize_pose_graph
            fn = self._pgo_fn = optimize_pose_graph
        c = self.cfg
        kw = dict(robust=c.pgo_robust, fixed_node=0, max_iterations=c.pgo_max_iterations, init=c.pgo_init)
        params = inspect.signature(fn).parameters
        for k, v in (("max_correspondence_distance", c.pgo_max_correspondence_distance),
                     ("preference_loop_closure", c.pgo_preference_loop_closure),
                     ("edge_prune_threshold", c.pgo_edge_prune_threshold)):
            if k in params:
                kw[k] = v
        return fn(graph, **kw)

    # ----------------------------------------------------------------------------- bookkeeping
    def _odometry_information(self, older, newer) -> np.ndarray:
        """Σ GᵀG of the newer submap's centres (its local frame) within the correspondence distance of
        the older's (both local frames are the tracking frame; see the module docstring)."""
        from lsw.slam.loop.registration.register import information_matrix

        c = self.cfg
        info, n = information_matrix(newer.host_gaussians()["means"], older.host_gaussians()["means"],
                                     np.eye(4), c.odometry_correspondence_distance, frame="P",
                                     max_points=c.information_max_points, seed=c.seed,
                                     tree_Q=older.centre_tree())
        if n < c.odometry_min_correspondences or not np.all(np.isfinite(info)):
            log.info("loop closure: odometry edge %d-%d has %d centre correspondences; using %.3g·I",
                     older.id, newer.id, n, c.odometry_fallback_information)
            return c.odometry_fallback_information * np.eye(6)
        return info

    def _add_submap(self, submap) -> None:
        from lsw.slam.pgo.graph import Edge

        if int(submap.id) in self._node:
            raise ValueError(f"LoopCloser: submap {submap.id} was already added")
        if len(submap.keyframe_rgb) == 0:
            log.warning("loop closure: submap %d has no keyframe images; it cannot be detected", submap.id)
        if self.submaps:
            prev = np.asarray(self.submaps[-1].T_correction, np.float64)
            own = np.asarray(submap.T_correction, np.float64)
            if np.allclose(own, np.eye(4)) and not np.allclose(prev, np.eye(4)):
                # it was tracked in the shared local frame after its predecessor was corrected
                log.info("loop closure: submap %d starts with its predecessor's correction", submap.id)
                submap.T_correction = prev.copy()
        self.recognizer.add_submap(submap)
        self._node[int(submap.id)] = len(self.submaps)
        self.submaps.append(submap)
        if len(self.submaps) >= 2:
            older = self.submaps[-2]
            self.odometry_edges.append(Edge(len(self.submaps) - 2, len(self.submaps) - 1, np.eye(4),
                                            self._odometry_information(older, submap), False))

    def _refresh_descriptors(self) -> None:
        for s in self.submaps:
            if int(s.id) in self.recognizer.submap_ids:
                s.descriptors = self.recognizer.descriptors(s.id)

    # ----------------------------------------------------------------------------- detection
    def detect(self, query_id: int, others=None) -> list[LoopCandidate]:
        """Visual candidates of submap ``query_id`` among ``others`` (default: all earlier submaps),
        filtered by the geometric overlap of the Gaussian means under the current corrections."""
        from lsw.slam.loop.detection import overlap_ratio

        c = self.cfg
        q = int(query_id)
        if others is None:
            others = [int(s.id) for s in self.submaps[: self._node[q]]]
        others = [o for o in others if (q, int(o)) not in self._tried]
        if q not in self.recognizer.submap_ids:
            return []
        vis = self.recognizer.candidates(q, others, c.self_similarity_percentile, c.min_interval,
                                         c.cross_statistic)
        out = []
        sub_q = self.submaps[self._node[q]]
        for j, s_cross, thr in vis:
            cand = LoopCandidate(q, j, s_cross, thr)
            sub_j = self.submaps[self._node[j]]
            # local means, their corrections and the submaps' cached local trees (no tree over a whole submap
            # per candidate; the query's tree is the one its next odometry edge uses)
            trees = {"tree_p": sub_q.centre_tree(), "tree_q": sub_j.centre_tree()} if c.overlap_method == "coverage" \
                else {}
            cand.overlap = overlap_ratio(sub_q.host_gaussians()["means"], sub_j.host_gaussians()["means"],
                                         c.overlap_tau, c.overlap_max_points, c.overlap_method, c.seed,
                                         T_p=sub_q.T_correction, T_q=sub_j.T_correction, **trees)
            cand.accepted = cand.overlap > c.overlap_min
            if not cand.accepted:
                cand.message = f"overlap {cand.overlap:.3f} <= {c.overlap_min}"
            out.append(cand)
        return out

    def _register_candidates(self, cands: list[LoopCandidate]) -> int:
        added = 0
        self._refresh_descriptors()
        todo = [cd for cd in cands if cd.accepted]
        if self.cfg.max_candidates > 0:
            todo = sorted(todo, key=lambda cd: -cd.s_cross)[: self.cfg.max_candidates]
        for cd in cands:
            self._tried.add((cd.query, cd.match))
        for cd in todo:
            P, Q = self.submaps[self._node[cd.query]], self.submaps[self._node[cd.match]]
            try:
                res = self._register(P, Q)
            except ValueError as exc:
                cd.message = f"registration failed: {exc}"
                log.warning("loop closure: %d->%d %s", cd.query, cd.match, cd.message)
                continue
            T = np.asarray(res.T_PQ, np.float64)
            info = np.asarray(res.information, np.float64)
            if not res.success:
                cd.message = f"registration unsuccessful: {getattr(res, 'message', '')}".strip()
                continue
            if T.shape != (4, 4) or not np.all(np.isfinite(T)) or info.shape != (6, 6) \
                    or not np.all(np.isfinite(info)):
                cd.message = "registration returned a non-finite transform or information"
                continue
            try:
                check_rigid(T, "T_PQ", tol=1e-4)
            except ValueError as exc:
                cd.message = str(exc)
                continue
            self.loop_edges.append(LoopEdgeRecord(cd.query, cd.match, T, 0.5 * (info + info.T),
                                                  float(res.residual)))
            cd.registered = True
            added += 1
        return added

    # ----------------------------------------------------------------------------- PGO
    def build_graph(self):
        """PoseGraph over the finished submaps: nodes = current corrections, odometry + loop edges."""
        from lsw.slam.pgo.graph import Edge, PoseGraph

        poses = np.stack([np.asarray(s.T_correction, np.float64) for s in self.submaps])
        edges = list(self.odometry_edges)
        for e in self.loop_edges:
            edges.append(Edge(self._node[e.Q], self._node[e.P], e.T_PQ, e.information, True))
        return PoseGraph(poses, edges, node_ids=[int(s.id) for s in self.submaps])

    def _run_pgo(self, report: LoopClosureReport) -> None:
        t0 = time.perf_counter()
        graph = self.build_graph()
        res = self._optimize(graph)
        n_odo = len(self.odometry_edges)
        kept = np.asarray(res.kept, bool)
        for e, k in zip(self.loop_edges, kept[n_odo:]):
            e.kept = bool(k)
        for s, T in zip(self.submaps, np.asarray(res.poses, np.float64)):
            T = check_rigid(T, f"PGO correction of submap {s.id}", tol=1e-6)
            old = np.asarray(s.T_correction, np.float64)
            report.increments[int(s.id)] = T @ invert_pose(old)
            report.corrections[int(s.id)] = T.copy()
            s.T_correction = T.copy()
        report.pgo_ran = True
        report.pgo = res
        report.newest_correction = np.array(self.submaps[-1].T_correction, dtype=np.float64)
        self.pgo_count += 1
        report.seconds["pgo"] = time.perf_counter() - t0

    def _finish_report(self, report: LoopClosureReport) -> LoopClosureReport:
        report.num_loop_edges = len(self.loop_edges)
        report.num_loop_edges_kept = sum(e.kept for e in self.loop_edges)
        if not report.pgo_ran and self.submaps:
            report.newest_correction = np.array(self.submaps[-1].T_correction, dtype=np.float64)
        self.reports.append(report)
        log.info("loop closure: %s", report.summary())
        return report

    # ----------------------------------------------------------------------------- entry points
    def on_submap_finished(self, submap) -> LoopClosureReport:
        """Add a finished submap; in online mode detect loops to earlier submaps, register the
        candidates and, if a loop edge was added, run the PGO and update every ``T_correction``."""
        t0 = time.perf_counter()
        self._add_submap(submap)
        report = LoopClosureReport(int(submap.id))
        report.seconds["add"] = time.perf_counter() - t0
        if not self.enabled or not self.cfg.online:
            return self._finish_report(report)
        t1 = time.perf_counter()
        report.candidates = self.detect(submap.id)
        report.seconds["detect"] = time.perf_counter() - t1
        return self._register_and_optimise(report)

    def finalize(self) -> LoopClosureReport:
        """Offline mode: detect over all pairs (each submap against the earlier ones), register, one
        PGO. Online mode: nothing is left to do (an empty report)."""
        report = LoopClosureReport(int(self.submaps[-1].id) if self.submaps else -1)
        if not self.enabled or self.cfg.online or not self.submaps:
            return self._finish_report(report)
        t1 = time.perf_counter()
        for s in self.submaps[1:]:
            report.candidates.extend(self.detect(s.id))
        report.seconds["detect"] = time.perf_counter() - t1
        return self._register_and_optimise(report)

    def _register_and_optimise(self, report: LoopClosureReport) -> LoopClosureReport:
        """Register the report's candidates; if any loop edge was added, run PGO; finish the report."""
        t2 = time.perf_counter()
        added = self._register_candidates(report.candidates)
        report.seconds["register"] = time.perf_counter() - t2
        if added:
            self._run_pgo(report)
        return self._finish_report(report)
