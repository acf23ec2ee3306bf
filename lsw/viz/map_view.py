"""The Gaussian map and trajectory of a run folder in the browser, served with viser (``lsw view RUN_DIR``).

    scene = load_run_scene("runs/desk")          # map, trajectory, keyframes (numpy; no viser needed)
    server = serve_scene(scene, host="127.0.0.1", port=8080)    # viser.ViserServer; server.stop() ends it

What is shown (world = the run's world frame, metres):
- the map as 3D Gaussian splats: RUN_DIR/global_map.ply when ``lsw eval`` wrote it (the merged map, refined
  when ``lsw eval --refine-iterations`` ran), else the submaps/submap_NNN.ply of ``lsw run`` concatenated
  (they are already in the corrected world frame); covariance Σ = R diag(exp(log_scales))² Rᵀ, opacity
  sigmoid(opacity_logits), colour clipped to [0, 1];
- the estimated trajectory (trajectory.txt) and, when present, the ground truth (trajectory_gt.txt, written
  by the report) rigidly aligned onto it;
- one camera frustum per keyframe (metrics.json ``timing.per_frame``; intrinsics from metrics.json),
  coloured by submap: clicking one moves that browser's view to the keyframe's pose; a slider does the same.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lsw.viz import require

log = logging.getLogger(__name__)

_PALETTE = np.array([(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
                     (70, 240, 240), (240, 50, 230), (210, 245, 60), (0, 128, 128), (170, 110, 40)], np.uint8)


@dataclass
class RunScene:
    """What ``lsw view`` shows of a run folder. gaussians: host dict (means, log_scales, quats wxyz,
    opacity_logits, colors), world frame; c2w (N,4,4) estimated poses; gt_c2w (N,4,4) aligned ground truth
    or None; keyframes: [(trajectory row, frame index, submap id or -1)]; intrinsics of the tracked images
    (lsw.io.types.Intrinsics) or None; source: which file the map came from."""
    run_dir: Path
    gaussians: dict
    source: str
    c2w: np.ndarray
    gt_c2w: np.ndarray | None = None
    keyframes: list = field(default_factory=list)
    intrinsics: object = None
    metrics: dict = field(default_factory=dict)


def load_run_scene(run_dir, max_gaussians: int = 0, seed: int = 0) -> RunScene:
    """Read a run folder (see the module doc). ``max_gaussians`` > 0: keep that many Gaussians, uniformly
    subsampled (``seed``). FileNotFoundError / ValueError name the file that is missing or bad."""
    from lsw.eval.run_eval import intrinsics_from_metrics, read_submap_plys
    from lsw.io.ply import read_gaussians_ply
    from lsw.io.trajectory import read_tum_trajectory
    from lsw.slam.submap import GAUSSIAN_KEYS
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"RUN_DIR {run_dir}: no such folder")
    if max_gaussians < 0:
        raise ValueError(f"--max-gaussians must be >= 0, got {max_gaussians}")
    metrics = {}
    if (run_dir / "metrics.json").is_file():
        try:
            metrics = json.loads((run_dir / "metrics.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{run_dir / 'metrics.json'}: not valid JSON ({exc})") from None
        if not isinstance(metrics, dict):
            raise ValueError(f"{run_dir / 'metrics.json'}: expected a JSON object")
    if (run_dir / "global_map.ply").is_file():
        g = read_gaussians_ply(run_dir / "global_map.ply")
        ev = metrics.get("eval") or {}
        it = ev.get("refine_iterations")
        refined = (ev.get("global_map") or {}).get("refined", bool(it))
        source = "global_map.ply (" + ((f"refined, {it} iterations" if it else "refined") if refined else "merged") + ")"
    else:
        parts = [p for _, p in read_submap_plys(run_dir)]
        if not parts:
            raise FileNotFoundError(f"RUN_DIR {run_dir}: no global_map.ply and no submaps/submap_NNN.ply (is it "
                                    f"a folder written by lsw run?)")
        g = {k: np.concatenate([p[k] for p in parts]) for k in GAUSSIAN_KEYS}
        source = f"submaps/ ({len(parts)} submaps)"
    if max_gaussians and len(g["means"]) > max_gaussians:
        keep = np.sort(np.random.default_rng(seed).choice(len(g["means"]), max_gaussians, replace=False))
        g = {k: v[keep] for k, v in g.items()}
    traj = run_dir / "trajectory.txt"
    if not traj.is_file():
        raise FileNotFoundError(f"RUN_DIR {run_dir}: no trajectory.txt")
    ts, c2w = read_tum_trajectory(traj)
    gt = None
    if (run_dir / "trajectory_gt.txt").is_file():
        gt = _aligned_ground_truth(ts, c2w, *read_tum_trajectory(run_dir / "trajectory_gt.txt"))
    return RunScene(run_dir=run_dir, gaussians=g, source=source, c2w=c2w, gt_c2w=gt,
                    keyframes=_keyframes(metrics, len(c2w)), intrinsics=intrinsics_from_metrics(metrics),
                    metrics=metrics)


def _aligned_ground_truth(ts, c2w, ts_gt, gt):
    """Ground-truth poses matched to ``ts`` (same timestamp within 1 ms), rigidly aligned onto the estimate;
    None when fewer than 3 match."""
    from lsw.eval.metrics import ate
    from lsw.geometry import invert_pose
    if len(ts_gt) == 0:
        return None
    idx = np.clip(np.searchsorted(ts_gt, ts), 0, len(ts_gt) - 1)
    prev = np.clip(idx - 1, 0, len(ts_gt) - 1)
    idx = np.where(np.abs(ts_gt[prev] - ts) < np.abs(ts_gt[idx] - ts), prev, idx)
    ok = np.abs(ts_gt[idx] - ts) < 1e-3
    if ok.sum() < 3:
        return None
    T = ate(c2w[ok], gt[idx[ok]])["T_align"]            # gt ≈ T · est
    return np.einsum("ij,njk->nik", invert_pose(T), gt[idx[ok]])


def _keyframes(metrics: dict, n_rows: int) -> list:
    per_frame = (metrics.get("timing") or {}).get("per_frame") or []
    per_kf = (metrics.get("keyframe_render") or {}).get("per_keyframe") or []
    submap_of = {int(k["keyframe"]): int(k["submap"]) for k in per_kf
                 if k.get("keyframe") is not None and k.get("submap") is not None}
    if len(per_frame) != n_rows:
        return []
    return [(row, int(r["index"]), submap_of.get(int(r["index"]), -1)) for row, r in enumerate(per_frame)
            if r.get("keyframe") and r.get("index") is not None]


def splat_arrays(g: dict) -> tuple:
    """(centers (N,3), covariances (N,3,3), rgbs (N,3) in [0,1], opacities (N,1)) float32 for viser."""
    from scipy.spatial.transform import Rotation
    q = np.asarray(g["quats"], np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix() if len(q) else np.zeros((0, 3, 3))
    s2 = np.exp(2.0 * np.asarray(g["log_scales"], np.float64))
    cov = np.einsum("nij,nj,nkj->nik", R, s2, R)
    opac = 1.0 / (1.0 + np.exp(-np.asarray(g["opacity_logits"], np.float64)))
    return (np.asarray(g["means"], np.float32), cov.astype(np.float32),
            np.clip(np.asarray(g["colors"], np.float32), 0.0, 1.0), opac.reshape(-1, 1).astype(np.float32))


def _up_direction(c2w) -> np.ndarray:
    """Mean camera up (−y of OpenCV cameras) over the poses, unit length."""
    up = -np.asarray(c2w)[:, :3, 1].mean(axis=0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def serve_scene(scene: RunScene, host: str = "127.0.0.1", port: int = 8080):
    """Start a viser server showing ``scene``; returns the ViserServer (``get_port()`` the bound port; viser
    takes the next free one when ``port`` is busy, 0 = any)."""
    viser = require("viser", "lsw view")
    import viser.transforms as vtf
    server = viser.ViserServer(host=host, port=int(port), label=f"lsw view: {scene.run_dir.name}", verbose=False)
    up = _up_direction(scene.c2w) if len(scene.c2w) else np.array([0.0, 0.0, 1.0])
    server.scene.set_up_direction(tuple(float(x) for x in up))
    centers, cov, rgbs, opac = splat_arrays(scene.gaussians)
    if len(centers):
        server.scene.add_gaussian_splats("/map", centers=centers, covariances=cov, rgbs=rgbs, opacities=opac)
    pts = np.concatenate([centers.reshape(-1, 3), scene.c2w[:, :3, 3].astype(np.float32)])
    lo, hi = (np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)) if len(pts) else (-np.ones(3), np.ones(3))
    extent = float(max(np.linalg.norm(hi - lo), 0.1))

    def strip(name, c2w, color):
        p = np.asarray(c2w)[:, :3, 3].astype(np.float32)
        if len(p) >= 2:
            return server.scene.add_line_segments(name, np.stack([p[:-1], p[1:]], axis=1), color,
                                                  thickness=3.0, thickness_units="screen")
        return None

    trails = [h for h in (strip("/trajectory/estimated", scene.c2w, (255, 140, 0)),
                          strip("/trajectory/ground_truth", scene.gt_c2w, (60, 120, 255))
                          if scene.gt_c2w is not None else None) if h is not None]
    it = scene.intrinsics
    fov = 2.0 * np.arctan2(it.height / 2.0, it.fy) if it is not None else np.deg2rad(60.0)
    aspect = it.width / it.height if it is not None else 4.0 / 3.0
    poses, frusta = [], []

    def jump(client, k):
        T = scene.c2w[scene.keyframes[k][0]]
        with client.atomic():
            client.camera.position = T[:3, 3]
            client.camera.wxyz = vtf.SO3.from_matrix(T[:3, :3]).wxyz
        slider.value = k

    for k, (row, index, submap) in enumerate(scene.keyframes):
        T = scene.c2w[row]
        poses.append(T)
        color = tuple(int(c) for c in _PALETTE[submap % len(_PALETTE)]) if submap >= 0 else (20, 20, 20)
        h = server.scene.add_camera_frustum(f"/keyframes/frame_{index:06d}", fov=float(fov), aspect=float(aspect),
                                            scale=0.04 * extent, color=color, thickness=2.0, thickness_units="screen",
                                            wxyz=vtf.SO3.from_matrix(T[:3, :3]).wxyz, position=T[:3, 3])
        h.on_click(lambda event, k=k: jump(event.client, k))
        frusta.append(h)

    # initial view: back from the scene centre along the mean viewing direction, looking at it
    centre = 0.5 * (lo + hi)
    fwd = scene.c2w[:, :3, 2].mean(axis=0) if len(scene.c2w) else np.array([0.0, 0.0, 1.0])
    fwd = fwd / max(np.linalg.norm(fwd), 1e-9)
    server.initial_camera.position = tuple(float(x) for x in centre - 0.9 * extent * fwd + 0.35 * extent * up)
    server.initial_camera.look_at = tuple(float(x) for x in centre)

    m = scene.metrics
    ate = (m.get("ate") or {}).get("rmse")
    server.gui.add_markdown(f"**{scene.run_dir.name}**  \nmap: {scene.source}, {len(centers):,} Gaussians  \n"
                            f"{len(scene.c2w)} frames, {len(scene.keyframes)} keyframes"
                            + (f"  \nATE RMSE {100 * ate:.2f} cm" if ate is not None else ""))
    show_traj = server.gui.add_checkbox("trajectory", initial_value=True)
    show_kf = server.gui.add_checkbox("keyframes", initial_value=True)
    slider = server.gui.add_slider("keyframe", min=0, max=max(len(poses) - 1, 1), step=1, initial_value=0,
                                   disabled=not poses)
    go = server.gui.add_button("view from keyframe", disabled=not poses)

    @show_traj.on_update
    def _(_event):
        for h in trails:
            h.visible = show_traj.value

    @show_kf.on_update
    def _(_event):
        for h in frusta:
            h.visible = show_kf.value

    @go.on_click
    def _(event):
        if event.client is not None and poses:
            jump(event.client, int(slider.value))

    return server
