"""Pose graph optimisation: Jacobians, objective conventions vs the shared references, LM, inits, robustness."""
from __future__ import annotations

import numpy as np
import pytest

from lsw.geometry import invert_pose, se3_exp, so3_exp, so3_log
from lsw.slam.pgo.g2o import read_g2o
from lsw.slam.pgo import solver as pgo
from lsw.slam.pgo.solver import optimize_pose_graph, pose_graph_objective
from lsw.slam.pgo.initialisation import chordal_initialization, spanning_tree_initialization
from lsw.slam.pgo.graph import Edge, PoseGraph

# SOURCES.md: best reference χ² per convention (θ, g2o)
REFERENCE = {
    "tinyGrid3D": {"theta_gtsam": (18.616, 8.0326), "qvec_g2o": (20.768, 6.72788)},
    "smallGrid3D": {"theta_gtsam": (1033.9, 536.85), "qvec_g2o": (1184.85, 458.154)},
    "parking-garage": {"theta_gtsam": (1.26838, 1.24773), "qvec_g2o": (1.28541, 1.23869)},
    "sphere2500": {"theta_gtsam": (1351.36, 820.66), "qvec_g2o": (1581.33, 727.150)},
    "torus3D": {"theta_gtsam": (24233.0, 14916.3), "qvec_g2o": (25401.6, 14574.7)},
}


def _g2o(shared_dir, name):
    return shared_dir / "data" / "g2o" / f"{name}.g2o"


def test_batched_so3_matches_geometry(rng):
    phis = [np.zeros(3), rng.normal(size=3) * 1e-9, rng.normal(size=3) * 1e-5, rng.normal(size=3),
            np.array([np.pi - 1e-6, 0.0, 0.0]), np.array([0.3, -2.0, 1.1]) / np.linalg.norm([0.3, -2.0, 1.1]) * 3.1]
    phis = np.stack(phis)
    R = pgo.so3_exp_b(phis)
    for k, phi in enumerate(phis):
        assert np.allclose(R[k], so3_exp(phi), atol=1e-12)
    back = pgo.so3_log_b(R)
    for k, phi in enumerate(phis):
        assert np.allclose(so3_exp(back[k]), R[k], atol=1e-9)
        assert np.allclose(back[k], so3_log(R[k]), atol=1e-7)
    # Jr⁻¹: Log(Exp(φ) Exp(δ)) ≈ φ + Jr⁻¹ δ
    phi = rng.normal(size=(1, 3))
    d = 1e-6 * rng.normal(size=3)
    lhs = so3_log(so3_exp(phi[0]) @ so3_exp(d)) - phi[0]
    assert np.allclose(lhs, pgo.so3_right_jacobian_inv_b(phi)[0] @ d, atol=1e-11)


def test_jacobians_match_finite_differences(rng):
    P = np.stack([se3_exp(rng.normal(size=6)) for _ in range(2)])
    Z = se3_exp(rng.normal(size=6) * 0.5)
    ed = pgo._Edges(PoseGraph(P, [Edge(0, 1, Z, np.eye(6))]))
    R, t = P[:, :3, :3], P[:, :3, 3]
    _, Ji, Jj = pgo._residuals(R, t, ed, jacobians=True)
    h = 1e-6
    for node, J in ((0, Ji[0]), (1, Jj[0])):
        num = np.zeros((6, 6))
        for k in range(6):
            d = np.zeros((2, 6))
            d[node, k] = h
            ep = pgo._residuals(*pgo._apply_update(R, t, d), ed)
            d[node, k] = -h
            em = pgo._residuals(*pgo._apply_update(R, t, d), ed)
            num[:, k] = (ep - em)[0] / (2 * h)
        assert np.abs(num - J).max() < 1e-7


@pytest.mark.parametrize("name", ["tinyGrid3D", "smallGrid3D", "parking-garage"])
def test_objective_reproduces_reference_table(shared_dir, name):
    g = read_g2o(_g2o(shared_dir, name))
    for ref, (theta, qvec) in REFERENCE[name].items():
        sol = read_g2o(shared_dir / "data" / "g2o" / "reference" / f"{name}.{ref}.g2o")
        assert sol.node_ids == g.node_ids
        assert pose_graph_objective(g, sol.poses, "theta") == pytest.approx(theta, rel=1e-4)
        assert pose_graph_objective(g, sol.poses, "g2o") == pytest.approx(qvec, rel=1e-4)


@pytest.mark.parametrize("name, init", [("tinyGrid3D", "file"), ("tinyGrid3D", "chordal"),
                                        ("smallGrid3D", "file"), ("smallGrid3D", "chordal"),
                                        ("smallGrid3D", "tree"), ("parking-garage", "file"),
                                        ("sphere2500", "chordal"), ("torus3D", "chordal")])
def test_reaches_reference_objective(shared_dir, name, init):
    g = read_g2o(_g2o(shared_dir, name))
    best = min(v[0] for v in REFERENCE[name].values())
    res = optimize_pose_graph(g, init=init)
    assert res.converged
    assert res.objective <= best * (1 + 1e-3), (res.objective, best)
    assert res.objective == pytest.approx(pose_graph_objective(g, res.poses), rel=1e-12)
    assert np.allclose(res.poses[0], g.poses[0])  # fixed node keeps its pose
    assert res.kept.all() and np.all(res.edge_weights == 1.0)
    R = res.poses[:, :3, :3]
    assert np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max() < 1e-9


def _ring(rng, n=24, noise=0.002, info_scale=1000.0):
    """Ground-truth poses on a circle, noisy odometry edges, true loop edges; point-to-point-like Ω."""
    gt = []
    for k in range(n):
        a = 2 * np.pi * k / n
        T = np.eye(4)
        T[:3, :3] = so3_exp(np.array([0.0, 0.0, a]) + 0.05 * np.sin(k) * np.array([1.0, 0.0, 0.0]))
        T[:3, 3] = [2 * np.cos(a), 2 * np.sin(a), 0.1 * np.sin(3 * a)]
        gt.append(T)
    gt = np.stack(gt)
    info = info_scale * np.diag([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
    edges = []
    for k in range(n - 1):
        Z = invert_pose(gt[k]) @ gt[k + 1] @ se3_exp(noise * rng.normal(size=6))
        edges.append(Edge(k, k + 1, Z, info, False))
    for i, j in ((0, n - 1), (2, n - 3), (5, n - 6)):
        edges.append(Edge(i, j, invert_pose(gt[i]) @ gt[j], info, True))
    poses = [gt[0]]
    for e in edges[:n - 1]:
        poses.append(poses[-1] @ e.T_ij)  # odometry-chained initial guess (drifts)
    return gt, PoseGraph(np.stack(poses), edges)


def _false_loop(gt, i, j):
    wrong = invert_pose(gt[i]) @ gt[j] @ se3_exp(np.array([1.5, -1.0, 0.5, 0.0, 1.2, 0.4]))
    return Edge(i, j, wrong, 1000.0 * np.diag([1.0, 1.0, 1.0, 0.5, 0.5, 0.5]), True)


def test_robust_rejects_false_loop_and_keeps_true_ones(rng):
    gt, g = _ring(rng)
    g.edges.append(_false_loop(gt, 3, 15))
    false_idx = len(g.edges) - 1
    res = optimize_pose_graph(g, robust=True)
    loops = np.array([e.is_loop for e in g.edges])
    assert not res.kept[false_idx] and res.edge_weights[false_idx] < 0.25
    assert res.kept[loops & (np.arange(len(g.edges)) != false_idx)].all()
    assert res.kept[~loops].all() and np.all(res.edge_weights[~loops] == 1.0)
    clean = optimize_pose_graph(PoseGraph(g.poses, g.edges[:false_idx]))  # the graph without the false edge
    assert np.abs(res.poses - clean.poses).max() < 1e-6
    err_clean = np.abs(clean.poses[:, :3, 3] - gt[:, :3, 3]).max()
    plain = optimize_pose_graph(g, robust=False)
    assert plain.kept.all()
    err_plain = np.abs(plain.poses[:, :3, 3] - gt[:, :3, 3]).max()
    assert err_clean < 0.05 and err_plain > 5 * err_clean
    # the objective is over kept edges: the pruned false edge does not count
    assert res.objective == pytest.approx(pose_graph_objective(g, res.poses, mask=res.kept))


def test_robust_keeps_all_on_a_correct_graph(rng):
    gt, g = _ring(rng)
    res = optimize_pose_graph(g, robust=True)
    assert res.kept.all() and np.all(res.edge_weights > 0.5)
    plain = optimize_pose_graph(g)
    assert np.abs(res.poses - plain.poses).max() < 1e-6
    odo_only = optimize_pose_graph(PoseGraph(g.poses, [e for e in g.edges if not e.is_loop]))
    rms = lambda P: np.sqrt(np.mean((P[:, :3, 3] - gt[:, :3, 3]) ** 2))  # noqa: E731
    assert rms(res.poses) < rms(odo_only.poses)  # the true loops help
    # μ is a parameter: a tiny μ switches every loop edge off
    res = optimize_pose_graph(g, robust=True, mu=1e-12)
    assert not res.kept[[e.is_loop for e in g.edges]].any()


def test_line_process_weight_follows_open3d_rule(rng):
    _, g = _ring(rng)
    assert pgo.line_process_weight(g, 0.05, 2.0) == pytest.approx(2.0 * 0.05**2 * 1000.0)


def test_initialisations_are_exact_without_noise(rng):
    gt, g = _ring(rng, noise=0.0)
    g.poses = np.tile(np.eye(4), (len(gt), 1, 1))
    g.poses[0] = gt[0]
    for init in (chordal_initialization, spanning_tree_initialization):
        P = init(g, 0)
        assert np.abs(P - gt).max() < 1e-9
    g.poses[7] = gt[7]
    P = chordal_initialization(g, 7)
    assert np.abs(P - gt).max() < 1e-9


def test_fixed_node_and_bad_arguments(rng):
    gt, g = _ring(rng)
    res = optimize_pose_graph(g, fixed_node=5)
    assert np.allclose(res.poses[5], g.poses[5])
    with pytest.raises(ValueError, match="fixed_node"):
        optimize_pose_graph(g, fixed_node=len(gt))
    with pytest.raises(ValueError, match="init"):
        optimize_pose_graph(g, init="magic")
    bad = g.copy()
    bad.edges.append(Edge(0, 99, np.eye(4), np.eye(6)))
    with pytest.raises(ValueError, match="outside"):
        optimize_pose_graph(bad)
    bad = g.copy()
    bad.edges[0].T_ij = bad.edges[0].T_ij * 2.0
    with pytest.raises(ValueError, match="not a rigid"):
        optimize_pose_graph(bad)
    bad = g.copy()
    bad.edges[0].information = np.full((6, 6), np.nan)
    with pytest.raises(ValueError, match="information"):
        optimize_pose_graph(bad)
    # a graph with no edges is returned as it is
    res = optimize_pose_graph(PoseGraph(gt[:3], []))
    assert np.allclose(res.poses, gt[:3]) and res.objective == 0.0
