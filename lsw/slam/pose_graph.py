"""Pose graph data structure: nodes are SE(3) poses, edges are relative-pose measurements.

An edge ``Edge(i, j, T_ij, information, is_loop)`` says ``T_ij ≈ T_i⁻¹ T_j`` (pose j expressed in the
frame of pose i), with a 6×6 information matrix in **translation-first** order (rows/cols 0:3 are the
translation residual, 3:6 the rotation residual). Odometry edges (``is_loop=False``) are trusted; loop
edges may be switched off by the robust (line-process) solver in :mod:`lsw.slam.pgo`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lsw.geometry import rigid_error


@dataclass
class Edge:
    """Relative-pose measurement between nodes ``i`` and ``j``.

    i, j: node indices (0..N-1, i != j); T_ij: (4,4) float64, measurement of ``T_i⁻¹ T_j``;
    information: (6,6) float64 symmetric, translation first; is_loop: loop-closure edge (may be rejected
    by the robust solver) rather than odometry.
    """

    i: int
    j: int
    T_ij: np.ndarray
    information: np.ndarray = field(default_factory=lambda: np.eye(6))
    is_loop: bool = False

    def __post_init__(self):
        self.i = int(self.i)
        self.j = int(self.j)
        self.T_ij = np.asarray(self.T_ij, dtype=np.float64)
        self.information = np.asarray(self.information, dtype=np.float64)
        self.is_loop = bool(self.is_loop)


@dataclass
class PoseGraph:
    """Poses (N,4,4) float64 (node i's pose T_i, e.g. a submap correction or a c2w) and a list of edges.

    ``node_ids`` (optional, length N) keeps external ids (e.g. the vertex ids of a g2o file) so a writer
    can round-trip them; node i of the arrays is ``node_ids[i]`` outside.
    """

    poses: np.ndarray
    edges: list = field(default_factory=list)
    node_ids: list | None = None

    def __post_init__(self):
        self.poses = np.asarray(self.poses, dtype=np.float64)
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4):
            raise ValueError(f"PoseGraph: poses must have shape (N,4,4), got {self.poses.shape}")
        self.edges = list(self.edges)
        if self.node_ids is not None and len(self.node_ids) != len(self.poses):
            raise ValueError(f"PoseGraph: {len(self.node_ids)} node_ids for {len(self.poses)} poses")

    @property
    def num_nodes(self) -> int:
        return int(self.poses.shape[0])

    def add_edge(self, i: int, j: int, T_ij: np.ndarray, information: np.ndarray | None = None,
                 is_loop: bool = False) -> Edge:
        e = Edge(i, j, T_ij, np.eye(6) if information is None else information, is_loop)
        self.edges.append(e)
        return e

    def validate(self, tol: float = 1e-4) -> None:
        """Raise ValueError naming the first bad node or edge (shapes, indices, rigidity, finiteness)."""
        n = self.num_nodes
        if n == 0:
            raise ValueError("PoseGraph: no nodes")
        if not np.all(np.isfinite(self.poses)):
            bad = int(np.flatnonzero(~np.isfinite(self.poses).reshape(n, -1).all(1))[0])
            raise ValueError(f"PoseGraph: pose of node {bad} is not finite")
        R = self.poses[:, :3, :3]
        orth = np.abs(np.einsum("nki,nkj->nij", R, R) - np.eye(3)).max(axis=(1, 2))
        det = np.abs(np.linalg.det(R) - 1.0)
        last = np.abs(self.poses[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
        bad_nodes = np.flatnonzero(np.maximum(np.maximum(orth, det), last) > tol)
        if bad_nodes.size:
            raise ValueError(f"PoseGraph: pose of node {int(bad_nodes[0])} is not a rigid transform")
        for k, e in enumerate(self.edges):
            if not (0 <= e.i < n and 0 <= e.j < n):
                raise ValueError(f"PoseGraph: edge {k} ({e.i}->{e.j}) names a node outside 0..{n - 1}")
            if e.i == e.j:
                raise ValueError(f"PoseGraph: edge {k} connects node {e.i} to itself")
            if e.T_ij.shape != (4, 4) or rigid_error(e.T_ij) > tol:
                raise ValueError(f"PoseGraph: edge {k} ({e.i}->{e.j}) measurement is not a rigid 4x4 transform")
            if e.information.shape != (6, 6) or not np.all(np.isfinite(e.information)):
                raise ValueError(f"PoseGraph: edge {k} ({e.i}->{e.j}) information is not a finite 6x6 matrix")
            if np.abs(e.information - e.information.T).max() > 1e-9 * max(1.0, np.abs(e.information).max()):
                raise ValueError(f"PoseGraph: edge {k} ({e.i}->{e.j}) information is not symmetric")

    def edge_arrays(self):
        """Edges as arrays: I (E,) int64, J (E,) int64, Z (E,4,4), Omega (E,6,6), is_loop (E,) bool."""
        E = len(self.edges)
        I = np.fromiter((e.i for e in self.edges), dtype=np.int64, count=E)
        J = np.fromiter((e.j for e in self.edges), dtype=np.int64, count=E)
        Z = np.stack([e.T_ij for e in self.edges]) if E else np.zeros((0, 4, 4))
        Om = np.stack([e.information for e in self.edges]) if E else np.zeros((0, 6, 6))
        loop = np.fromiter((e.is_loop for e in self.edges), dtype=bool, count=E)
        return I, J, Z, Om, loop

    def copy(self) -> "PoseGraph":
        return PoseGraph(self.poses.copy(),
                         [Edge(e.i, e.j, e.T_ij.copy(), e.information.copy(), e.is_loop) for e in self.edges],
                         None if self.node_ids is None else list(self.node_ids))
