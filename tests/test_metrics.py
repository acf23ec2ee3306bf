"""Metrics against hand-computable cases and scikit-image."""
from __future__ import annotations

import numpy as np
import pytest

from lsw.geometry import make_pose, se3_exp, so3_exp
from lsw.eval.metrics import (associate, ate, ate_tum_files, depth_l1, psnr, reconstruction_metrics, rpe, sample_mesh_points, ssim,
                         umeyama_alignment)


def _traj(n=30, seed=0):
    r = np.random.default_rng(seed)
    return np.stack([se3_exp(np.concatenate([r.normal(0, 1, 3), r.normal(0, 0.5, 3)])) for _ in range(n)])


def test_associate():
    ia, ib = associate([0.0, 1.0, 2.0, 3.0], [0.01, 0.99, 1.005, 2.5, 3.015], max_dt=0.02)
    assert ia.tolist() == [0, 1, 3] and ib.tolist() == [0, 2, 4]
    ia, ib = associate([0.0, 0.001], [0.0005], max_dt=0.02)  # one-to-one: the closer wins
    assert ia.size == 1 and ib.tolist() == [0]
    assert associate([], [1.0])[0].size == 0


def test_ate_rigid_and_sim3():
    gt = _traj()
    T = se3_exp(np.array([1.0, -2.0, 0.5, 0.3, -0.2, 0.9]))
    est = np.einsum("ij,njk->nik", T, gt)
    r = ate(est, gt)
    assert r["rmse"] < 1e-9 and r["n"] == 30 and r["scale"] == 1.0
    np.testing.assert_allclose(r["T_align"], np.linalg.inv(T), atol=1e-9)
    # scaled estimate: rigid alignment leaves an error, Sim(3) removes it and finds the scale
    est_s = gt.copy()
    est_s[:, :3, 3] *= 2.0
    assert ate(est_s, gt)["rmse"] > 0.1
    r3 = ate(est_s, gt, sim3=True)
    assert r3["rmse"] < 1e-9 and r3["scale"] == pytest.approx(0.5)


def test_ate_hand_case():
    # four points on a square, estimate scaled by 2: the best rigid fit is the identity, each error 1 m
    gt = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)
    r = ate(2 * gt, gt)
    assert r["rmse"] == pytest.approx(1.0) and r["max"] == pytest.approx(1.0) and r["median"] == pytest.approx(1.0)
    # without alignment, a constant offset of (3, 4, 0) gives 5 m
    r = ate(gt + [3, 4, 0], gt, align=False)
    assert r["rmse"] == pytest.approx(5.0) and r["mean"] == pytest.approx(5.0)
    # errors 0, 0, 3, 4 without alignment: rmse = sqrt(25/4) = 2.5, mean 1.75
    est = gt.copy()
    est[2, 0] += 3
    est[3, 2] += 4
    r = ate(est, gt, align=False)
    assert r["rmse"] == pytest.approx(2.5) and r["mean"] == pytest.approx(1.75) and r["max"] == pytest.approx(4)
    with pytest.raises(ValueError, match="non-finite"):
        ate(np.full((4, 3), np.nan), gt)
    with pytest.raises(ValueError):
        ate(gt[:3], gt)


def test_umeyama_recovers_transform(rng):
    src = rng.normal(size=(50, 3))
    R = so3_exp(np.array([0.4, -1.0, 0.2]))
    dst = 1.7 * src @ R.T + [1, 2, 3]
    T, s = umeyama_alignment(src, dst, with_scale=True)
    assert s == pytest.approx(1.7)
    np.testing.assert_allclose(T[:3, :3], 1.7 * R, atol=1e-10)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3], atol=1e-10)
    # a reflection is never returned
    T, _ = umeyama_alignment(src, src * [1, 1, -1])
    assert np.linalg.det(T[:3, :3]) > 0


def test_rpe():
    gt = _traj(10, 1)
    r = rpe(gt, gt)
    assert r["trans_rmse"] < 1e-12 and r["rot_rmse"] < 1e-6 and r["n"] == 9
    # gt moves 1 m along x per frame, estimate 1.1 m: 0.1 m error per step; rotation error 0
    gt = np.stack([make_pose(np.eye(3), [k, 0, 0]) for k in range(5)])
    est = np.stack([make_pose(np.eye(3), [1.1 * k, 0, 0]) for k in range(5)])
    r = rpe(est, gt)
    assert r["trans_rmse"] == pytest.approx(0.1) and r["rot_mean"] == pytest.approx(0.0, abs=1e-9)
    assert rpe(est, gt, delta=2)["trans_mean"] == pytest.approx(0.2)
    # a constant 10 degree yaw offset per step
    est = np.stack([make_pose(so3_exp([0, 0, np.radians(10) * k]), [k, 0, 0]) for k in range(5)])
    assert rpe(est, gt)["rot_mean"] == pytest.approx(10.0)
    with pytest.raises(ValueError):
        rpe(est, gt, delta=5)


def test_psnr_and_depth_l1():
    gt = np.zeros((8, 8, 3))
    pred = np.full((8, 8, 3), 0.1)  # mse 0.01 -> 20 dB
    assert psnr(pred, gt) == pytest.approx(20.0)
    assert psnr(gt, gt) == float("inf")
    mask = np.zeros((8, 8), bool)
    mask[:2] = True
    pred2 = gt.copy()
    pred2[:2] = 0.01  # mse 1e-4 on the masked rows -> 40 dB
    assert psnr(pred2, gt, mask=mask) == pytest.approx(40.0)
    with pytest.raises(ValueError):
        psnr(pred, gt[:4])
    d_gt = np.array([[1.0, 0.0], [2.0, 3.0]])
    d_pred = np.array([[1.5, 9.0], [2.0, 2.0]])
    assert depth_l1(d_pred, d_gt) == pytest.approx(0.5)  # (0.5 + 0 + 1) / 3; gt = 0 ignored
    with pytest.raises(ValueError, match="no pixel"):
        depth_l1(d_pred, np.zeros((2, 2)))


def test_ssim_matches_skimage(rng):
    skm = pytest.importorskip("skimage.metrics")
    from scipy.ndimage import gaussian_filter

    a = rng.uniform(size=(48, 64, 3))
    b = np.clip(gaussian_filter(a, (1, 1, 0)) + rng.normal(0, 0.05, a.shape), 0, 1)
    ref = skm.structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                    data_range=1, channel_axis=-1)
    assert ssim(a, b) == pytest.approx(ref, abs=1e-10)
    g = a[..., 0]
    ref_g = skm.structural_similarity(g, b[..., 0], gaussian_weights=True, sigma=1.5,
                                      use_sample_covariance=False, data_range=1)
    assert ssim(g, b[..., 0]) == pytest.approx(ref_g, abs=1e-10)
    assert ssim(a, a) == pytest.approx(1.0)
    assert ssim(a, 1 - a) < 0
    with pytest.raises(ValueError):
        ssim(a[:5, :5], b[:5, :5])


def test_reconstruction_metrics():
    gt = np.stack(np.meshgrid(np.arange(10) * 0.1, np.arange(10) * 0.1, [0.0]), -1).reshape(-1, 3)
    pred = gt + [0, 0, 0.03]
    r = reconstruction_metrics(pred, gt, threshold=0.05)
    assert r["accuracy"] == pytest.approx(0.03) and r["completion"] == pytest.approx(0.03)
    assert r["precision"] == 1.0 and r["recall"] == 1.0 and r["f1"] == 1.0
    r = reconstruction_metrics(pred, gt, threshold=0.02)
    assert r["precision"] == 0.0 and r["f1"] == 0.0
    # half of gt missing from pred plus 25 outliers 1 m away: precision 50/75, recall 50/100
    out = np.full((25, 3), 5.0)
    r = reconstruction_metrics(np.concatenate([gt[:50], out]), gt, threshold=0.05)
    assert r["precision"] == pytest.approx(50 / 75) and r["recall"] == pytest.approx(0.5)
    assert r["f1"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert r["n_pred"] == 75 and r["n_gt"] == 100
    with pytest.raises(ValueError):
        reconstruction_metrics(np.zeros((0, 3)), gt)


def test_sample_mesh_points():
    v = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    p = sample_mesh_points((v, f), 2000, seed=3)
    assert p.shape == (2000, 3) and np.all(p[:, 2] == 0)
    assert p[:, 0].min() >= 0 and p[:, 0].max() <= 2 and p[:, 1].min() >= 0 and p[:, 1].max() <= 1
    assert abs(p[:, 0].mean() - 1.0) < 0.05  # uniform by area
    np.testing.assert_array_equal(p, sample_mesh_points((v, f), 2000, seed=3))
    r = reconstruction_metrics(p, sample_mesh_points((v, f), 2000, seed=4), threshold=0.05)
    assert r["f1"] > 0.95


def test_ate_tum_files(tmp_path):
    from lsw.io.trajectory import write_tum_trajectory

    gt = _traj(12, 2)
    t = 100.0 + np.arange(12) / 30.0
    est = gt.copy()
    est[:, 0, 3] += np.where(np.arange(12) % 2 == 0, 0.01, -0.01)  # +-1 cm along x
    write_tum_trajectory(tmp_path / "gt.txt", t, gt)
    write_tum_trajectory(tmp_path / "est.txt", t[::2] + 0.004, est[::2])  # every other frame, 4 ms late
    r = ate_tum_files(tmp_path / "est.txt", tmp_path / "gt.txt")
    assert r["n"] == 6 and r["rmse"] < 1e-9  # the even frames are all +1 cm: removed by the alignment
    with pytest.raises(ValueError, match="no timestamps"):
        ate_tum_files(tmp_path / "est.txt", tmp_path / "gt.txt", max_dt=0.001)
