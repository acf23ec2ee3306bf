"""Loop detection: keyframe descriptors, self/cross similarity, candidate selection, overlap ratio."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from lsw.config import LoopClosureConfig
from lsw.slam.loop.detection import (PlaceRecognizer, build_vocabulary, cross_similarity_score,
                                     overlap_ratio, select_candidates, self_similarity_score,
                                     thumbnail_descriptor, top_k_pairs)


def place_image(seed: int, W: int = 160, H: int = 120) -> np.ndarray:
    """A procedural 'place': random filled rectangles, circles and lines on a coloured background."""
    r = np.random.default_rng(seed)
    im = np.full((H, W, 3), r.uniform(0.2, 0.8, 3), np.float32)
    for _ in range(25):
        c = tuple(float(x) for x in r.uniform(0, 1, 3))
        k = r.integers(3)
        a = tuple(int(v) for v in r.integers(0, [W, H]))
        if k == 0:
            b = tuple(int(v) for v in np.array(a) + r.integers(5, 40, 2))
            cv2.rectangle(im, a, b, c, -1)
        elif k == 1:
            cv2.circle(im, a, int(r.integers(3, 20)), c, -1)
        else:
            cv2.line(im, a, tuple(int(v) for v in r.integers(0, [W, H])), c, 2)
    return im


def revisit(im: np.ndarray, dx=3.0, dy=2.0, angle=0.0, scale=1.0, gain=1.15, offset=0.03) -> np.ndarray:
    """The same place seen again: shifted / rotated / zoomed and with another exposure."""
    H, W = im.shape[:2]
    M = cv2.getRotationMatrix2D((W / 2, H / 2), angle, scale)
    M[:, 2] += (dx, dy)
    out = cv2.warpAffine(im, M, (W, H), borderMode=cv2.BORDER_REFLECT)
    return np.clip(out * gain + offset, 0, 1).astype(np.float32)


@pytest.mark.parametrize("bow_weight", [0.5, 1.0, 0.0])
def test_keyframe_most_similar_to_its_revisit(bow_weight):
    pr = PlaceRecognizer(LoopClosureConfig(bow_weight=bow_weight))
    n = 8
    for i in range(n):
        pr.add_keyframe(0, i, place_image(i))
    for i in range(n):  # alternate shifted+brightened and rotated+zoomed+darkened revisits
        pr.add_keyframe(1, i, revisit(place_image(i)) if i % 2 == 0 else
                        revisit(place_image(i), dx=-2, dy=1, angle=6.0, scale=1.1, gain=0.9, offset=0.0))
    a, b = pr.descriptors(0), pr.descriptors(1)
    assert a.shape == b.shape and a.shape[0] == n
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    S = pr.similarity(a, b)
    assert np.array_equal(S.argmax(axis=1), np.arange(n))
    off = S[~np.eye(n, dtype=bool)].reshape(n, n - 1)
    assert np.all(np.diag(S) - off.max(axis=1) > 0.2)  # a clear margin over every other place


def test_vocabulary_rebuild_keeps_descriptors_consistent():
    cfg = LoopClosureConfig(vocab_size=64)
    pr = PlaceRecognizer(cfg)
    pr.add_keyframe(0, 0, place_image(0))
    pr.add_keyframe(0, 1, place_image(1))
    d0 = pr.descriptors(0)
    built = pr._vocab_built_at
    for i in range(6):                       # > 2x keyframes: the vocabulary is rebuilt
        pr.add_keyframe(1 + i // 3, i % 3, place_image(10 + i))
    pr.add_keyframe(3, 0, revisit(place_image(0)))
    d_all0 = pr.descriptors(0)
    assert pr._vocab_built_at > built
    assert d_all0.shape == d0.shape == (2, 64 + cfg.thumb_width * cfg.thumb_height)
    s = pr.similarity(pr.descriptors(3), d_all0)[0]
    assert s.argmax() == 0 and s[0] > 0.6
    # a textureless (constant) keyframe has no ORB features and a zero thumbnail: finite, no match
    pr.add_keyframe(4, 0, np.full((120, 160, 3), 0.5, np.float32))
    d4 = pr.descriptors(4)
    assert np.all(np.isfinite(d4)) and np.abs(pr.similarity(d4, d_all0)).max() < 1e-6


def test_build_vocabulary_recovers_clusters(rng):
    centres = rng.integers(0, 256, size=(4, 32), dtype=np.uint8)
    bits = np.unpackbits(centres, axis=1)
    noisy = []
    for c in range(4):
        for _ in range(50):
            b = bits[c].copy()
            flip = rng.choice(256, size=10, replace=False)
            b[flip] ^= 1
            noisy.append(np.packbits(b))
    voc = build_vocabulary(np.stack(noisy), k=4, iterations=10, seed=0)
    # every true centre is (nearly) one of the learned words
    d = np.abs(voc[None, :, :] - bits[:, None, :].astype(np.float32)).sum(-1)
    assert np.all(d.min(axis=1) <= 3)


def test_thumbnail_is_brightness_invariant_and_checks_size():
    im = place_image(3)
    a = thumbnail_descriptor(im)
    b = thumbnail_descriptor(np.clip(im * 0.8 + 0.05, 0, 1))
    assert float(a @ b) > 0.99
    small = thumbnail_descriptor(cv2.resize(im, (20, 15), interpolation=cv2.INTER_AREA))  # < 32x24
    assert small.shape == a.shape and float(small @ a) > 0.7
    with pytest.raises(ValueError, match="empty shape"):
        thumbnail_descriptor(np.zeros((0, 10, 3), np.float32))


def test_self_and_cross_similarity_scores():
    S = np.array([[1.0, 0.9, 0.1], [0.9, 1.0, 0.5], [0.1, 0.5, 1.0]])
    assert self_similarity_score(S, 50) == pytest.approx(0.5)     # off-diagonal {0.9, 0.1, 0.5}
    assert self_similarity_score(S, 0) == pytest.approx(0.1)
    assert np.isnan(self_similarity_score(np.ones((1, 1)), 50))   # one keyframe: undefined
    C = np.array([[0.2, 0.3], [0.8, 0.4]])
    assert cross_similarity_score(C, 50, "max") == pytest.approx(0.8)
    assert cross_similarity_score(C, 50, "percentile") == pytest.approx(0.35)
    with pytest.raises(ValueError, match="cross_statistic"):
        cross_similarity_score(C, 50, "mean")


def test_select_candidates_rules():
    selfs = {10: 0.6, 0: 0.7, 5: 0.4, 8: float("nan"), 9: 0.3}
    cross = {0: 0.65, 5: 0.45, 8: 0.62, 9: 0.99, 7: 0.5}
    out = select_candidates(10, cross, selfs, interval_min=2)
    got = {i: thr for i, _, thr in out}
    assert 0 in got and got[0] == pytest.approx(0.6)   # 0.65 > min(0.6, 0.7)
    assert 5 in got and got[5] == pytest.approx(0.4)   # 0.45 > min(0.6, 0.4)
    assert 8 in got and got[8] == pytest.approx(0.6)   # 1-keyframe submap: only the query's score
    assert 9 not in got                                # |10 − 9| < interval_min
    assert 7 not in got                                # 7 has no self score, 0.5 < 0.6
    assert [c[0] for c in out] == [0, 8, 5]            # sorted by s_cross
    # both undefined: the fallback decides; NaN fallback = no candidate
    assert select_candidates(3, {0: 0.5}, {3: np.nan, 0: np.nan}, 2, fallback=0.4)[0][0] == 0
    assert select_candidates(3, {0: 0.5}, {3: np.nan, 0: np.nan}, 2) == []
    assert select_candidates(3, {2: 0.9}, {3: 0.1, 2: 0.1}, interval_min=1)[0][0] == 2


def panorama_views(seed: int, offsets, **revisit_kw) -> list:
    """160x120 windows of a 480x120 procedural panorama (a camera panning across one place)."""
    pano = place_image(seed, W=480, H=120)
    return [revisit(pano[:, o:o + 160].copy(), **revisit_kw) for o in offsets]


def test_recognizer_candidates_end_to_end():
    pr = PlaceRecognizer(LoopClosureConfig())
    for s in range(5):                                 # 5 submaps, each panning over its own place
        for k, im in enumerate(panorama_views(s, (0, 40, 80), dx=0, dy=0, gain=1.0, offset=0.0)):
            pr.add_keyframe(s, k, im)
    for k, im in enumerate(panorama_views(1, (20, 60, 100), angle=3.0)):   # submap 5 revisits place 1
        pr.add_keyframe(5, k, im)
    selfs = [pr.self_similarity(s) for s in range(6)]
    out = pr.candidates(5, range(5), percentile=50, interval_min=2, statistic="max")
    assert [c[0] for c in out] == [1], (out, selfs)
    # the paper's literal "same percentile of the cross matrix" ranks the revisit first but is stricter:
    # with partially overlapping views it stays below the median self similarity (no candidate here)
    pct = [pr.cross_similarity(5, j, 50, "percentile") for j in range(5)]
    assert int(np.argmax(pct)) == 1
    out_p = pr.candidates(5, range(5), percentile=50, interval_min=2, statistic="percentile")
    assert [c[0] for c in out_p] in ([], [1])
    assert pr.candidates(5, range(5), interval_min=5) == []


def test_top_k_pairs():
    S = np.array([[0.1, 0.9, 0.2], [0.3, 0.2, 0.8], [0.7, 0.1, 0.1]])
    rows, cols = top_k_pairs(S, 2)
    assert list(rows) == [0, 1] and list(cols) == [1, 2]


def _plane(x0, x1, y0, y1, z, step):
    xs, ys = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], axis=1)


def test_overlap_ratio_known_overlap(rng):
    P = _plane(0.0, 2.0, 0.0, 1.0, 0.0, 0.02) + rng.normal(0, 0.003, (5000, 3))
    Q = _plane(1.0, 3.0, 0.0, 1.0, 0.0, 0.02) + rng.normal(0, 0.003, (5000, 3))
    half = overlap_ratio(P, Q, tau=0.1, max_points=3000)
    assert 0.45 < half < 0.56
    assert overlap_ratio(P, P + 0.01, tau=0.1) > 0.99
    far = P + np.array([0.0, 0.0, 0.5])                 # same shape, 0.5 m away: no overlap
    assert overlap_ratio(P, far, tau=0.1) == 0.0
    assert overlap_ratio(P, np.zeros((0, 3)), tau=0.1) == 0.0
    # the supplementary's reciprocal-pair formula separates touching from disjoint clouds only
    assert overlap_ratio(P, Q, tau=0.1, method="reciprocal") > 0.9
    assert overlap_ratio(P, far, tau=0.1, method="reciprocal") == 0.0
    # deterministic for a fixed seed
    assert overlap_ratio(P, Q, 0.1, 1000, seed=3) == overlap_ratio(P, Q, 0.1, 1000, seed=3)


def test_overlap_ratio_in_own_frames_with_cached_trees(rng):
    """Sets given in their own frames (T_p, T_q) with prebuilt local trees give the ratio of the world-frame
    sets; a tree that does not hold its set is refused."""
    from scipy.spatial import cKDTree

    from lsw.geometry import invert_pose, make_pose, so3_exp
    P = _plane(0.0, 2.0, 0.0, 1.0, 0.0, 0.02) + rng.normal(0, 0.003, (5000, 3))
    Q = _plane(1.0, 3.0, 0.0, 1.0, 0.0, 0.02) + rng.normal(0, 0.003, (5000, 3))
    T_p = make_pose(so3_exp([0.3, -0.2, 1.1]), [2.0, -1.0, 0.5])
    T_q = make_pose(so3_exp([-0.4, 0.9, 0.2]), [-3.0, 0.5, 1.5])
    P_loc = P @ invert_pose(T_p)[:3, :3].T + invert_pose(T_p)[:3, 3]
    Q_loc = Q @ invert_pose(T_q)[:3, :3].T + invert_pose(T_q)[:3, 3]
    for method in ("coverage", "reciprocal"):
        for max_points in (3000, 20000):
            world = overlap_ratio(P, Q, 0.1, max_points, method=method, seed=2)
            local = overlap_ratio(P_loc, Q_loc, 0.1, max_points, method=method, seed=2, T_p=T_p, T_q=T_q,
                                  tree_p=cKDTree(P_loc), tree_q=cKDTree(Q_loc))
            assert abs(local - world) <= 1.0 / min(max_points, len(P)), (method, max_points)
    assert 0.45 < overlap_ratio(P_loc, Q_loc, 0.1, 3000, T_p=T_p, T_q=T_q) < 0.56
    with pytest.raises(ValueError, match="tree_q holds"):
        overlap_ratio(P_loc, Q_loc, 0.1, T_p=T_p, T_q=T_q, tree_q=cKDTree(P_loc[:10]))
    with pytest.raises(ValueError, match="method"):
        overlap_ratio(P, Q, 0.1, method="icp")
