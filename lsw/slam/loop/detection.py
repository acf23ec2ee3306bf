"""Loop detection: global keyframe descriptors, self/cross similarity of submaps, geometric overlap.

Descriptor (works offline, no model weights): per keyframe the concatenation of
  - a bag of ORB words (OpenCV ORB on the image resized to ``orb_image_width`` px wide) quantised
    against a vocabulary learned from the run's own keyframes (Hamming k-majority clustering of the
    256-bit descriptors), TF-IDF weighted (smoothed idf over all keyframes seen so far), L2-normalised;
  - a zero-mean, unit-norm grey thumbnail (``thumb_width`` × ``thumb_height`` area average; its cosine
    is the ZNCC of the thumbnails, invariant to affine brightness changes),
weighted ``√w`` and ``√(1−w)`` (``w = bow_weight``) and L2-normalised, so the cosine of two descriptors
is ``w·cos_bow + (1−w)·cos_thumb`` (when both images have ORB features).

Vocabulary policy (online): the raw ORB descriptors of every keyframe are kept (≤ 500×32 bytes each).
The vocabulary is (re)built from a seeded sample of them whenever the number of keyframes has doubled
since the last build (so O(log N) builds), and every keyframe's word histogram is then recomputed;
idf is recomputed at every query. All descriptors returned at one moment are therefore consistent with
each other (descriptors from different moments are not comparable: re-query, they are cheap).

Loop candidates (paper §3.3, supplementary "Loop Detection"):
  - s_self(i): the p-th percentile of the pairwise cosine similarities of submap i's keyframes
    (off-diagonal pairs only; undefined — NaN — for a 1-keyframe submap);
  - s_cross(i, j): ``cross_statistic = "max"`` (default): the largest keyframe-pair similarity between
    the submaps, as LoopSplat's code does (src/entities/lc.py compares every cross similarity of a query
    keyframe against that keyframe's own p-th-percentile self similarity and accepts on any hit);
    ``"percentile"``: the p-th percentile of the K_i×K_j cross matrix (the paper's literal wording);
  - candidate when s_cross > min(s_self(i), s_self(j)) over the defined self similarities (if neither
    submap has one, the median of all defined self similarities seen so far) and |i − j| ≥ interval_min.
Overlap ratio of the Gaussian means (current world poses), see :func:`overlap_ratio` (it can use the submaps'
cached local-frame KD-trees).
"""
from __future__ import annotations

import logging

import numpy as np

from lsw.config import LoopClosureConfig
from lsw.geometry import invert_pose

log = logging.getLogger(__name__)

_BITS = 256  # ORB descriptor length in bits


# ------------------------------------------------------------------------------ image descriptors

def _to_gray_u8(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim == 3 and rgb.shape[2] >= 3:
        g = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]
    elif rgb.ndim == 2:
        g = rgb
    else:
        raise ValueError(f"keyframe image: expected (H,W,3) or (H,W), got shape {rgb.shape}")
    g = np.asarray(g, dtype=np.float64)
    if rgb.dtype != np.uint8:
        g = g * 255.0
    return np.clip(g + 0.5, 0, 255).astype(np.uint8)


def thumbnail_descriptor(rgb: np.ndarray, width: int = 32, height: int = 24) -> np.ndarray:
    """(H,W,3) image → (width·height,) float32 zero-mean unit-norm grey thumbnail (area average;
    an image smaller than the thumbnail is first enlarged by pixel repetition).
    A constant image gives the zero vector."""
    g = _to_gray_u8(rgb).astype(np.float64)
    H, W = g.shape
    if H == 0 or W == 0:
        raise ValueError(f"keyframe image has an empty shape {g.shape}")
    if H < height or W < width:
        rep = int(np.ceil(max(height / H, width / W)))
        g = np.repeat(np.repeat(g, rep, axis=0), rep, axis=1)
        H, W = g.shape
    rows = np.linspace(0, H, height + 1).astype(int)[:-1]
    cols = np.linspace(0, W, width + 1).astype(int)[:-1]
    s = np.add.reduceat(np.add.reduceat(g, rows, axis=0), cols, axis=1)
    cnt = np.outer(np.diff(np.append(rows, H)), np.diff(np.append(cols, W)))
    t = (s / cnt).ravel()
    t -= t.mean()
    n = np.linalg.norm(t)
    return (t / n if n > 1e-9 else np.zeros_like(t)).astype(np.float32)


def orb_descriptors(rgb: np.ndarray, n_features: int = 500, image_width: int = 320,
                    fast_threshold: int = 10) -> np.ndarray:
    """ORB descriptors (n, 32) uint8 of an image resized to ``image_width`` px wide (aspect kept).
    Returns an empty (0, 32) array if the image has no corners."""
    import cv2  # lazily: the SLAM core imports without OpenCV

    g = _to_gray_u8(rgb)
    H, W = g.shape
    scale = image_width / float(W)
    if abs(scale - 1.0) > 1e-6:
        g = cv2.resize(g, (image_width, max(int(round(H * scale)), 1)),
                       interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    orb = cv2.ORB_create(nfeatures=int(n_features), fastThreshold=int(fast_threshold))
    _, desc = orb.detectAndCompute(g, None)
    if desc is None:
        return np.zeros((0, 32), np.uint8)
    return np.ascontiguousarray(desc, dtype=np.uint8)


def _nearest_word(bits: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(n,256) and (k,256) 0/1 float32 → (n,) index of the centre at the smallest Hamming distance
    |b|₁ + |c|₁ − 2 b·c (the first on ties). |b|₁ is the same for every centre of a row, so it is left out:
    the values are integers (exact in float32), the argmin the same."""
    return np.argmin(centers.sum(1)[None, :] - 2.0 * (bits @ centers.T), axis=1)


def build_vocabulary(desc: np.ndarray, k: int, iterations: int = 8, seed: int = 0) -> np.ndarray:
    """Hamming k-majority clustering of binary descriptors (n,32) uint8 → (k',256) float32 0/1 centres
    (k' = min(k, n)). Empty clusters are re-seeded from random descriptors."""
    rng = np.random.default_rng(seed)
    packed = np.asarray(desc, np.uint8)
    bits = np.unpackbits(packed, axis=1).astype(np.float32)
    n = bits.shape[0]
    if n == 0:
        return np.zeros((0, _BITS), np.float32)
    k = min(int(k), n)
    centers = bits[rng.choice(n, size=k, replace=False)].copy()
    for _ in range(int(iterations)):
        assign = _nearest_word(bits, centers)
        counts = np.bincount(assign, minlength=k).astype(np.float32)
        order = np.argsort(assign, kind="stable")
        present = np.flatnonzero(counts)
        sums = np.zeros((k, _BITS), np.float32)
        starts = np.concatenate([[0], np.cumsum(counts[present])[:-1]]).astype(np.int64)
        # per-cluster bit counts: the packed descriptors sorted by cluster, unpacked, summed per run (exact)
        sums[present] = np.add.reduceat(np.unpackbits(packed[order], axis=1), starts, axis=0, dtype=np.int32)
        empty = counts == 0
        centers = (sums >= 0.5 * np.maximum(counts, 1)[:, None]).astype(np.float32)
        if empty.any():
            centers[empty] = bits[rng.choice(n, size=int(empty.sum()), replace=False)]
    return centers


def word_histogram(desc: np.ndarray, vocabulary: np.ndarray, size: int) -> np.ndarray:
    """Counts (size,) float32 of the nearest vocabulary word (Hamming) of each descriptor."""
    h = np.zeros(size, np.float32)
    if len(desc) == 0 or len(vocabulary) == 0:
        return h
    bits = np.unpackbits(np.asarray(desc, np.uint8), axis=1).astype(np.float32)
    words = _nearest_word(bits, vocabulary)
    return np.bincount(words, minlength=size)[:size].astype(np.float32)


# ------------------------------------------------------------------------------ place recognition

class PlaceRecognizer:
    """Keyframe descriptor database.

    ``config``: an object with the descriptor fields of ``lsw.config.LoopClosureConfig`` (orb_features,
    orb_image_width, vocab_size, vocab_iterations, bow_weight, thumb_width, thumb_height, seed).
    """

    def __init__(self, config=None):
        if config is None:
            config = LoopClosureConfig()
        self.cfg = config
        self._keys: list[tuple[int, int]] = []          # (submap_id, kf_index) per keyframe, in order
        self._orb: list[np.ndarray] = []
        self._thumb: list[np.ndarray] = []
        self._hist: list[np.ndarray | None] = []
        self._by_submap: dict[int, list[int]] = {}
        self._vocab: np.ndarray | None = None
        self._vocab_built_at = 0
        self._cache: np.ndarray | None = None           # (N,D) descriptors of all keyframes, or None

    # ----------------------------------------------------------------------------- database
    @property
    def submap_ids(self) -> list[int]:
        return list(self._by_submap)

    def add_keyframe(self, submap_id: int, kf_index: int, rgb: np.ndarray) -> None:
        """Describe one keyframe (rgb (H,W,3) float32 in [0,1] or uint8) of submap ``submap_id``."""
        key = (int(submap_id), int(kf_index))
        c = self.cfg
        gray = _to_gray_u8(rgb)   # once for both descriptors (grey uint8 input passes through unchanged)
        if self._bow_weight() > 0:
            orb = orb_descriptors(gray, c.orb_features, c.orb_image_width)
        else:
            orb = np.zeros((0, 32), np.uint8)
        thumb = thumbnail_descriptor(gray, c.thumb_width, c.thumb_height)
        self._by_submap.setdefault(key[0], []).append(len(self._keys))
        self._keys.append(key)
        self._orb.append(orb)
        self._thumb.append(thumb)
        self._hist.append(None)
        self._cache = None

    def add_submap(self, submap) -> None:
        """Describe every keyframe of a ``Submap`` (its ``keyframe_rgb``) unless already present."""
        if int(submap.id) in self._by_submap:
            return
        for k in range(len(submap.keyframe_rgb)):
            self.add_keyframe(submap.id, k, submap.keyframe_color(k))

    def _bow_weight(self) -> float:
        w = float(self.cfg.bow_weight)
        if not 0.0 <= w <= 1.0:
            raise ValueError(f"loop closure config: bow_weight must be in [0, 1], got {w}")
        return w

    # ----------------------------------------------------------------------------- vocabulary
    def _ensure_vocabulary(self) -> None:
        n = len(self._keys)
        if self._bow_weight() == 0 or n == 0:
            return
        if self._vocab is None or n >= 2 * self._vocab_built_at:
            rng = np.random.default_rng(self.cfg.seed)
            all_desc = np.concatenate(self._orb) if self._orb else np.zeros((0, 32), np.uint8)
            max_train = 20000
            if len(all_desc) > max_train:
                all_desc = all_desc[rng.choice(len(all_desc), size=max_train, replace=False)]
            self._vocab = build_vocabulary(all_desc, self.cfg.vocab_size, self.cfg.vocab_iterations,
                                           self.cfg.seed)
            self._vocab_built_at = n
            self._hist = [None] * n
            log.debug("loop detection: vocabulary of %d words from %d descriptors (%d keyframes)",
                      len(self._vocab), len(all_desc), n)
        for i, h in enumerate(self._hist):
            if h is None:
                self._hist[i] = word_histogram(self._orb[i], self._vocab, self.cfg.vocab_size)

    def _all_descriptors(self) -> np.ndarray:
        if self._cache is not None:
            return self._cache
        n = len(self._keys)
        c = self.cfg
        w = self._bow_weight()
        thumbs = np.stack(self._thumb) if n else np.zeros((0, c.thumb_width * c.thumb_height), np.float32)
        parts = []
        if w > 0:
            self._ensure_vocabulary()
            H = np.stack(self._hist) if n else np.zeros((0, c.vocab_size), np.float32)
            df = (H > 0).sum(0)
            idf = np.log((1.0 + n) / (1.0 + df)) + 1.0
            tf = H / np.maximum(H.sum(1, keepdims=True), 1.0)
            bow = tf * idf[None, :]
            bow /= np.maximum(np.linalg.norm(bow, axis=1, keepdims=True), 1e-12)
            parts.append(np.sqrt(w) * bow)
        if w < 1:
            parts.append(np.sqrt(1.0 - w) * thumbs)
        D = np.concatenate(parts, axis=1)
        D /= np.maximum(np.linalg.norm(D, axis=1, keepdims=True), 1e-12)
        self._cache = D.astype(np.float32)
        return self._cache

    def descriptors(self, submap_id: int) -> np.ndarray:
        """(K,D) float32 unit descriptors of submap ``submap_id``'s keyframes (in insertion order)."""
        if int(submap_id) not in self._by_submap:
            raise ValueError(f"loop detection: submap {submap_id} has no keyframes in the database")
        return self._all_descriptors()[self._by_submap[int(submap_id)]]

    @staticmethod
    def similarity(a_desc: np.ndarray, b_desc: np.ndarray) -> np.ndarray:
        """Cosine similarity matrix (Ka,Kb) of two sets of unit descriptors."""
        return np.clip(np.asarray(a_desc, np.float32) @ np.asarray(b_desc, np.float32).T, -1.0, 1.0)

    # ----------------------------------------------------------------------------- scores
    def self_similarity(self, submap_id: int, percentile: float = 50.0) -> float:
        d = self.descriptors(submap_id)
        return self_similarity_score(self.similarity(d, d), percentile)

    def cross_similarity(self, i: int, j: int, percentile: float = 50.0, statistic: str = "max") -> float:
        return cross_similarity_score(self.similarity(self.descriptors(i), self.descriptors(j)),
                                      percentile, statistic)

    def candidates(self, query_id: int, others, percentile: float = 50.0, interval_min: int = 2,
                   statistic: str = "max") -> list[tuple[int, float, float]]:
        """Visual loop candidates of submap ``query_id`` among ``others`` (ids):
        list of (other_id, s_cross, threshold) with s_cross > threshold, sorted by s_cross descending."""
        ids = [int(i) for i in others if int(i) in self._by_submap and int(i) != int(query_id)]
        selfs = {i: self.self_similarity(i, percentile) for i in ids + [int(query_id)]}
        all_self = [self.self_similarity(i, percentile) for i in self._by_submap]
        fallback = float(np.median([s for s in all_self if np.isfinite(s)])) \
            if any(np.isfinite(s) for s in all_self) else float("nan")
        cross = {i: self.cross_similarity(int(query_id), i, percentile, statistic) for i in ids}
        return select_candidates(int(query_id), cross, selfs, interval_min, fallback)


def self_similarity_score(S: np.ndarray, percentile: float) -> float:
    """p-th percentile of the off-diagonal entries of a (K,K) similarity matrix; NaN when K < 2."""
    S = np.asarray(S, np.float64)
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise ValueError(f"self similarity: expected a square matrix, got shape {S.shape}")
    K = S.shape[0]
    if K < 2:
        return float("nan")
    iu = np.triu_indices(K, 1)
    return float(np.percentile(S[iu], percentile))


def cross_similarity_score(S: np.ndarray, percentile: float, statistic: str = "max") -> float:
    """Score of a (Ka,Kb) cross-similarity matrix: its maximum ("max") or p-th percentile ("percentile")."""
    S = np.asarray(S, np.float64)
    if S.size == 0:
        return float("nan")
    if statistic == "max":
        return float(S.max())
    if statistic == "percentile":
        return float(np.percentile(S, percentile))
    raise ValueError(f"loop detection: cross_statistic must be 'max' or 'percentile', got {statistic!r}")


def select_candidates(query_id: int, cross: dict, self_scores: dict, interval_min: int,
                      fallback: float = float("nan")) -> list[tuple[int, float, float]]:
    """Loop candidates of ``query_id``: other ids i with |query − i| ≥ interval_min and
    cross[i] > min(self[query], self[i]) over the finite self scores (``fallback`` if neither is
    finite; no candidate if that is NaN too). Returns [(i, s_cross, threshold)] sorted by s_cross desc."""
    out = []
    for i, s_cross in cross.items():
        if abs(int(query_id) - int(i)) < int(interval_min) or not np.isfinite(s_cross):
            continue
        vals = [s for s in (self_scores.get(query_id, np.nan), self_scores.get(i, np.nan)) if np.isfinite(s)]
        thr = min(vals) if vals else fallback
        if np.isfinite(thr) and s_cross > thr:
            out.append((int(i), float(s_cross), float(thr)))
    return sorted(out, key=lambda c: -c[1])


def top_k_pairs(S: np.ndarray, k: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The keyframe pairs registration localises (LoopSplat's choice): the k rows of the (Ka,Kb)
    cross-similarity matrix with the best row maximum, and the k best columns likewise.
    Returns (rows (≤k,), cols (≤k,)) int arrays, best first."""
    S = np.asarray(S)
    if S.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    rows = np.argsort(-S.max(1), kind="stable")[:k]
    cols = np.argsort(-S.max(0), kind="stable")[:k]
    return rows, cols


# ------------------------------------------------------------------------------ geometric overlap

def _subsample(points: np.ndarray, n: int, rng) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[rng.choice(len(points), size=n, replace=False)]


def _to_frame(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (N,3) under the 4×4 rigid transform ``T``."""
    return points @ T[:3, :3].T + T[:3, 3]


def overlap_ratio(points_p: np.ndarray, points_q: np.ndarray, tau: float, max_points: int = 4000,
                  method: str = "coverage", seed: int = 0, *, T_p=None, T_q=None, tree_p=None,
                  tree_q=None) -> float:
    """Geometric overlap of two point sets (N,3), (M,3) (Gaussian means under the current world poses),
    in [0, 1].

    The sets may be given in their own frames: ``T_p`` / ``T_q`` (4×4, None = identity) map them into the
    common (world) frame, and ``tree_p`` / ``tree_q`` are optional scipy cKDTrees over ``points_p`` /
    ``points_q`` in those own frames (e.g. ``Submap.centre_tree()``, cached for a finished submap), so no
    tree over a full set is built here; the samples of one set are moved into the other's frame instead
    (distances are frame independent: the same ratio up to float rounding at exactly ``tau``).

    ``"coverage"`` (default): up to ``max_points`` seeded samples of each set are matched to the
    nearest point of the other (full) set; ratio = min(fraction of P samples within ``tau`` of Q,
    fraction of Q samples within ``tau`` of P) — what LoopSplat's code computes (src/gsr/overlap.py);
    it is ~0.5 for two clouds sharing half their surface.
    ``"reciprocal"``: the supplementary's formula, fraction of the reciprocal nearest-neighbour pairs
    K_PQ of the two subsamples that lie within ``tau``. Non-overlapping parts rarely form reciprocal
    pairs, so this saturates near 1 as soon as the clouds touch (it separates "touching" from
    "disjoint", not "half" from "full" overlap).
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points_p, np.float64).reshape(-1, 3)
    Q = np.asarray(points_q, np.float64).reshape(-1, 3)
    if len(P) == 0 or len(Q) == 0:
        return 0.0
    if not (tau > 0):
        raise ValueError(f"overlap_ratio: tau must be > 0, got {tau}")
    if method not in ("coverage", "reciprocal"):
        raise ValueError(f"overlap_ratio: method must be 'coverage' or 'reciprocal', got {method!r}")
    for name, tree, pts in (("tree_p", tree_p, P), ("tree_q", tree_q, Q)):
        if tree is not None and tree.n != len(pts):
            raise ValueError(f"overlap_ratio: {name} holds {tree.n} points, the set has {len(pts)}")
    rng = np.random.default_rng(seed)
    Ps, Qs = _subsample(P, max_points, rng), _subsample(Q, max_points, rng)
    eye = np.eye(4)
    T_p = eye if T_p is None else np.asarray(T_p, np.float64)
    T_q = eye if T_q is None else np.asarray(T_q, np.float64)
    same = np.array_equal(T_p, T_q)
    if method == "coverage":
        # P samples in Q's frame against all of Q, and Q samples in P's frame against all of P
        p_in_q = Ps if same else _to_frame(invert_pose(T_q) @ T_p, Ps)
        q_in_p = Qs if same else _to_frame(invert_pose(T_p) @ T_q, Qs)
        dp, _ = (tree_q if tree_q is not None else cKDTree(Q)).query(p_in_q, k=1, distance_upper_bound=tau)
        dq, _ = (tree_p if tree_p is not None else cKDTree(P)).query(q_in_p, k=1, distance_upper_bound=tau)
        return float(min(np.mean(dp < tau), np.mean(dq < tau)))
    Ps, Qs = _to_frame(T_p, Ps), _to_frame(T_q, Qs)      # reciprocal: the subsamples, in the common frame
    dp, ip = cKDTree(Qs).query(Ps, k=1)
    _, iq = cKDTree(Ps).query(Qs, k=1)
    mutual = iq[ip] == np.arange(len(Ps))
    if not mutual.any():
        return 0.0
    return float(np.mean(dp[mutual] < tau))
