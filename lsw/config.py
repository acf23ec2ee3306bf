"""The one SLAM configuration module: every config dataclass, built from YAML presets
(``lsw/configs/*.yaml``) and validated completely at load time.

A preset may name a parent with ``inherit_from: base.yaml``, or several (``inherit_from: [tum-paper.yaml,
fast.yaml]``: merged in order, later ones win), each resolved relative to the preset's folder (or a
bare preset name such as ``tum``); the child's keys override the parents' recursively.
Every key is validated against the dataclasses below, and a bad one raises one ``ValueError`` naming
the dotted key and the file (or ``--set`` for overrides): an unknown key, a value of the wrong type, a
non-finite number, or a value outside the field's range or choices. The range/choice of each field is
declared next to its default (``checked(default, check)``; bool fields need none) and one function,
:func:`validate`, applies them: :func:`load_config`, :func:`apply_overrides` and :meth:`Config.validate`
call it, so a bad value fails before the first frame. Command-line overrides use dotted keys,
``apply_overrides(cfg, ["mapping.iterations=50"])`` (values parsed with ``yaml.safe_load``).

    cfg = load_config("tum")                      # preset name, or a path to a YAML file
    cfg = load_config("my.yaml", overrides=["tracking.iterations=100"])
    cfg.validate()                                # after changing fields in Python

This module imports nothing from lsw.slam / lsw.kernels / lsw.eval (the layers above it use it).
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field

import yaml

from lsw.config_support import (FRACTION, NON_NEGATIVE, POSITIVE, PRESET_DIR, Check, at_least,  # noqa: F401
                                between, build_dataclass, check_value, checked, describe_fields, load_raw_sourced,
                                one_of, resolve_preset)


# ------------------------------------------------------------------------------------ dataclasses

@dataclass
class TrackingConfig:
    """Frame-to-model tracking (paper §3.1, supplementary Tab. "Per-dataset Hyperparameters")."""
    iterations: int = checked(200, NON_NEGATIVE)            # iter_t
    lambda_color: float = checked(0.6, FRACTION)           # λ_c: colour vs depth weight in the tracking loss
    lr_rotation: float = checked(0.002, POSITIVE)          # l_r (Adam, rotation part of the se(3) delta)
    lr_translation: float = checked(0.01, POSITIVE)        # l_t (Adam, translation part)
    lr_final_factor: float = checked(1.0, POSITIVE)        # exponential lr decay to this fraction at the last
                                                           # iteration (1: constant, as the paper)
    inlier_factor: float = checked(50.0, POSITIVE)         # drop pixels whose depth error > factor × median error
    inlier_refresh_every: int = checked(0, NON_NEGATIVE)   # recompute the inlier mask every N iterations (0: only at init)
    reinit_loss_ratio: float = checked(50.0, POSITIVE)     # init loss > ratio × running average → RGB-D odometry re-init
    reinit_with_odometry: bool = True  # re-initialise from RGB-D odometry (cv2.Odometry) on such a jump / failure
    first_pose_from_gt: bool = False   # True: the first frame takes its ground-truth pose (default: identity,
                                       # no ground truth inside SLAM; evaluation aligns the trajectory)
    cuda_graph: bool = True            # CUDA: capture one iteration as a CUDA graph, replay it (lsw.slam.frontend.tracking)
    jump_residual_ratio: float = checked(4.0, NON_NEGATIVE)  # lsw: failure if the median depth residual > ratio ×
                                                             # its running level (0: off)
    # the Gauss-Newton tracker and its frustum culling / failure recovery (lsw options)
    method: str = checked("adam", one_of("gn", "adam"))    # "adam": the paper's Adam through the rasteriser's adjoint
                                                           # (iterations, lr_*); "gn": Gauss-Newton / LM, coarse to fine (gn_*)
    gn_levels: int = checked(3, at_least(1))               # gn: pyramid levels (factor 2 each)
    gn_min_width: int = checked(40, at_least(8))           # ... the coarsest level is at least this wide (pixels)
    gn_iterations: int = checked(10, at_least(1))          # ... evaluations (renders) per pyramid level, at most
    gn_tol: float = checked(1e-4, POSITIVE)                # ... a level ends when a step is below this (m and rad)
    gn_evaluate_converged: bool = False   # ... true: a step below gn_tol is rendered before the level ends
                                          # (false: it is taken unevaluated, one render less)
    gn_damping: float = checked(1e-4, NON_NEGATIVE)        # ... initial Levenberg-Marquardt damping (× diag H)
    gn_min_decrease: float = checked(1e-3, NON_NEGATIVE)   # ... or when a kept step lowers the cost by less (relative; 0: off)
    gn_max_rejections: int = checked(1, NON_NEGATIVE)      # ... or after this many rejected steps in a row (0: off)
    gn_huber_color: float = checked(0.05, NON_NEGATIVE)    # ... Huber threshold of the colour residual (0-1; 0: least squares)
    gn_huber_depth: float = checked(0.02, NON_NEGATIVE)    # ... and of the depth residual (m)
    gn_max_depth_step: float = checked(0.05, NON_NEGATIVE)  # ... no depth residual across a step > this × depth
                                                            # between neighbours
    gn_exposure: bool = False          # gn: also estimate a per-frame affine exposure
    gn_depth_residual: str = checked("blended", one_of("blended", "surface"))  # gn: blended D − O_d, or the surface
    #                                    depth D / A − O_d (no pull of partly transparent renders towards the camera)
    gn_depth_noise: str = checked("constant", one_of("constant", "z2"))  # gn: "z2" weights depth residuals by the
    #                                    structured-light noise σ ∝ z² relative to the frame's median depth
    cull: bool = True                  # render only the Gaussians that can reach the predicted frustum
    cull_margin: float = checked(0.1, NON_NEGATIVE)        # ... fraction of the image size added around the frustum
    recovery: bool = True              # on a detected tracking failure re-localise, else start a new submap
    fail_loss_ratio: float = checked(0.0, NON_NEGATIVE)    # gn: failure when the final loss > ratio × its running level (0: off)
    depth_only_retry: bool = False     # gn, recovery: a frame still failed after the odometry retry is aligned once more
                                       # on depth alone (colour off: an exposure jump, glare) before it counts as failed
    depth_only_residual_ratio: float = checked(1.5, POSITIVE)  # ... kept only if its median depth residual is
                                       # within this x the running level of the last frames


@dataclass
class MappingConfig:
    """Keyframe mapping: submap expansion and optimisation (paper §3.1 + supplementary)."""
    keyframe_every: int = checked(1, at_least(1))          # a keyframe every N frames
    iterations: int = checked(100, NON_NEGATIVE)           # iter_m per keyframe
    new_submap_iterations: int = checked(100, NON_NEGATIVE)  # iterations for the first keyframe of a submap
    newest_fraction: float = checked(0.4, FRACTION)        # ≥ this share of iterations on the newest keyframe
    alpha_threshold: float = checked(0.98, FRACTION)       # α_thre: expand where rendered alpha < this
    depth_error_factor: float = checked(40.0, NON_NEGATIVE)  # … or where depth error > factor × median
    samples_per_keyframe: int = checked(30000, at_least(-1))  # M_k (-1 = all candidate pixels)
    new_submap_samples: int = checked(100000, at_least(-1))   # points seeded into a fresh submap (-1 = all)
    min_distance: float = checked(0.01, NON_NEGATIVE)      # ρ [m]: no new mean within this radius of an existing one
    min_scale: float = checked(0.0005, POSITIVE)           # clamp of the nearest-neighbour initial scale [m] (≤ max_scale)
    max_scale: float = checked(0.1, POSITIVE)              # ... and its upper clamp [m]
    opacity_init: float = checked(0.5, between(0, 1, open_lo=True, open_hi=True))  # opacity of a new Gaussian
    prune_opacity: float = checked(0.5, FRACTION)          # o_thre
    lambda_color: float = checked(1.0, NON_NEGATIVE)       # mapping loss weight of the colour term
    lambda_depth: float = checked(1.0, NON_NEGATIVE)       # ... of the depth L1 term
    lambda_reg: float = checked(1.0, NON_NEGATIVE)         # ... of the isotropic scale regulariser
    lambda_ssim: float = checked(0.2, FRACTION)            # colour term = (1 − λ)·L1 + λ·(1 − SSIM)
    # Gaussian-SLAM learning rates (VladimirYugay/Gaussian-SLAM src/entities/arguments.py)
    lr_means: float = checked(0.0001, POSITIVE)            # Adam learning rate of the means [m]
    lr_log_scales: float = checked(0.005, POSITIVE)        # ... of the log scales
    lr_quats: float = checked(0.001, POSITIVE)             # ... of the rotations (quaternions)
    lr_opacity: float = checked(0.05, POSITIVE)            # ... of the opacity logits
    lr_colors: float = checked(0.0025, POSITIVE)           # ... of the colours
    cuda_graph: bool = True            # CUDA: capture one iteration per update as a CUDA graph (lsw.slam.frontend.mapping)
    # keyframe selection, early stop and overlap with tracking (lsw options)
    keyframe_selection: str = checked("every", one_of("every", "motion"))  # "every": every keyframe_every frames;
                                       # "motion": when the camera moved > keyframe_translation m or
                                       # keyframe_rotation_deg from the last keyframe, or keyframe_every frames passed
    keyframe_translation: float = checked(0.05, NON_NEGATIVE)   # [m]
    keyframe_rotation_deg: float = checked(5.0, NON_NEGATIVE)   # [deg]
    early_stop_window: int = checked(0, NON_NEGATIVE)      # 0 = off; N: stop when the loss over the last N iterations
    early_stop_rel: float = checked(0.01, NON_NEGATIVE)    # ... fell by less than this fraction
    overlap: bool = False              # mapping overlaps tracking (lsw.slam.frontend.mapping_job): CUDA stream + worker
    neighbour_search: str = checked("auto", one_of("auto", "kdtree", "grid"))  # the expansion's ρ test / scales:
                                       # SciPy KD-trees on the host or Warp hash grids on the device (the same
                                       # Gaussians); "auto": grid on CUDA, kdtree on the CPU
    overlap_frames: int = checked(3, at_least(1))   # ... a keyframe's update is swapped in before frame kf + this


@dataclass
class SubmapConfig:
    """New-submap trigger: motion from the submap's first keyframe, or a fixed frame interval."""
    trigger: str = checked("motion", one_of("motion", "interval"))  # "motion" | "interval"
    translation_threshold: float = checked(0.5, NON_NEGATIVE)    # d_thre [m]
    rotation_threshold_deg: float = checked(50.0, NON_NEGATIVE)  # θ_thre [deg]
    interval: int = checked(50, at_least(1))               # frames per submap when trigger == "interval"
    max_keyframe_side: int = checked(640, NON_NEGATIVE)    # finished submaps keep keyframe images downsampled
                                                           # to this (0 = keep them as they are)
    carry_over: bool = False           # lsw: a new submap starts with the finished one's Gaussians on the surface the
                                       # new keyframe sees (lsw.slam.submap.gaussians_on_surface), so the frames after a
                                       # submap change track against a whole map instead of one keyframe's


_LOOP_PRESET_ALIASES = {"generic": "replica", "7scenes": "scannet"}   # dataset kinds without a preset
_REGISTRATION_PRESET_ALIASES = {"real": "tum"}                         # TUM, ScanNet(++): the same rates


def _preset_names() -> list:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


@dataclass
class LoopClosureConfig:
    """Loop detection + PGO settings (supplementary "Per-dataset Hyperparameters on Loop Closure";
    defaults are the real-data values, see :meth:`preset` for the per-dataset ones)."""
    online: bool = True                   # run on every finished submap (False: once, in finalize())
    self_similarity_percentile: float = checked(50.0, between(0, 100))   # p (33 on ScanNet++)
    cross_statistic: str = checked("max", one_of("max", "percentile"))
                                          # s_cross: "max" (LoopSplat code) | "percentile" (paper text)
    min_interval: int = checked(4, at_least(1))     # interval_min: |i − j| ≥ this (2 Replica, 4 TUM, 3 ScanNet,
                                                    # 1 ScanNet++)
    overlap_tau: float = checked(0.2, POSITIVE)     # τ₁ [m] (0.1 Replica/synthetic, 0.2 real)
    overlap_min: float = checked(0.2, FRACTION)     # keep candidates with overlap ratio > this (0.1 Replica)
    overlap_method: str = checked("coverage", one_of("coverage", "reciprocal"))
                                          # "coverage" (LoopSplat code) | "reciprocal" (supplementary formula)
    overlap_max_points: int = checked(4000, at_least(1))  # subsample of each submap's centres for the overlap ratio
    max_candidates: int = checked(0, NON_NEGATIVE)  # register at most this many candidates per query (0 = all)
    # descriptors (lsw.slam.loop.detection.PlaceRecognizer)
    orb_features: int = checked(500, at_least(1))   # ORB features per keyframe
    orb_image_width: int = checked(320, at_least(1))  # ... detected on the image resized to this width
    vocab_size: int = checked(256, at_least(1))     # words of the bag-of-words vocabulary (k-means of the ORB descriptors)
    vocab_iterations: int = checked(8, NON_NEGATIVE)  # ... k-means iterations
    bow_weight: float = checked(0.5, FRACTION)      # cosine = w·cos_BoW + (1 − w)·cos_thumbnail
    thumb_width: int = checked(32, at_least(1))     # thumbnail descriptor size (pixels)
    thumb_height: int = checked(24, at_least(1))    # ...
    # odometry edge information
    odometry_correspondence_distance: float = checked(0.05, POSITIVE)  # [m] centre pairs counted for the information
    odometry_min_correspondences: int = checked(100, NON_NEGATIVE)     # fewer: the fixed information below
    odometry_fallback_information: float = checked(1.0e4, POSITIVE)    # information · I₆ (1e4 ≈ 1 cm / 0.6° std)
    information_max_points: int = checked(20000, NON_NEGATIVE)   # (0 = all)
    # PGO (lsw.slam.pgo.solver.optimize_pose_graph)
    pgo_robust: bool = True               # line processes on the loop edges (robust PGO; false: plain least squares)
    pgo_max_iterations: int = checked(100, NON_NEGATIVE)   # Levenberg-Marquardt iterations, at most
    pgo_init: str = checked("file", one_of("file", "chordal", "tree", "spanning_tree"))  # initial poses: the current
                                          # ones, chordal relaxation or a spanning tree of the odometry
    pgo_max_correspondence_distance: float = checked(0.03, POSITIVE)   # μ = preference · d² · mean Ω[2,2] (Open3D rule)
    pgo_preference_loop_closure: float = checked(1.0, POSITIVE)   # the preference factor of μ (above)
    pgo_edge_prune_threshold: float = checked(0.25, FRACTION)    # loop edges whose line process ends below this are dropped
    seed: int = checked(0, NON_NEGATIVE)  # random seed of the vocabulary and the subsamples

    @classmethod
    def preset(cls, kind: str, **overrides) -> "LoopClosureConfig":
        """``loop.closure`` of the YAML preset ``kind`` (lsw/configs: "replica", "synthetic", "tum",
        "scannet", "scannetpp", ...; the dataset kinds "generic" and "7scenes" read "replica" and
        "scannet"), with ``overrides`` (field=value) applied."""
        name = _LOOP_PRESET_ALIASES.get(kind, kind)
        if name not in _preset_names():
            raise ValueError(f"LoopClosureConfig.preset: unknown dataset kind {kind!r} "
                             f"(one of {', '.join(sorted(_preset_names() + list(_LOOP_PRESET_ALIASES)))})")
        return dataclasses.replace(load_config(name).loop.closure, **overrides)


@dataclass
class RegistrationConfig:
    """3DGS registration settings. Learning-rate defaults are the paper's real-data values (TUM-RGBD,
    ScanNet, ScanNet++); Replica/synthetic use lr_rotation 0.003, lr_translation 0.001
    (``RegistrationConfig.preset("synthetic")``, the presets' ``loop.registration``)."""
    top_k: int = checked(2, at_least(1))          # keyframe pairs per loop (k)
    method: str = checked("gauss_newton", one_of("gauss_newton", "adam"))
                                       # "gauss_newton": LM on the dense-alignment normal equations, coarse
                                       # to fine (lsw.slam.loop.registration.gauss_newton); "adam": the paper's gradient
                                       # descent through the rasteriser's adjoint (iterations, lr_*, mode)
    gn_levels: int = checked(3, at_least(1))      # gauss_newton: pyramid levels (factor 2 each)
    gn_min_width: int = checked(40, at_least(1))  # ... the coarsest level is at least this wide (pixels)
    gn_iterations: int = checked(10, at_least(1))  # ... evaluations (renders) per level, at most
    gn_huber_color: float = checked(0.005, NON_NEGATIVE)  # ... Huber thresholds of the colour (0-1) and depth (m) residuals at
    gn_huber_depth: float = checked(0.002, NON_NEGATIVE)  # full resolution (× the downscale factor on coarser levels): small,
                                       # so the robust cost is close to the paper's L1 loss
    gn_max_depth_step: float = checked(0.05, NON_NEGATIVE)  # ... no depth residual across a step > this × depth
                                                            # between neighbours
    gn_damping: float = checked(1e-4, NON_NEGATIVE)  # ... initial Levenberg-Marquardt damping (× diag H)
    gn_tol: float = checked(1e-4, NON_NEGATIVE)   # ... a level ends when a kept step is below this (m and rad)
    iterations: int = checked(150, at_least(1))   # adam: iterations per keyframe localisation (at most)
    lr_rotation: float = checked(0.015, POSITIVE)  # pose_delta rotation part (rad)
    lr_translation: float = checked(0.005, POSITIVE)  # pose_delta translation part (m, camera frame)
    # lr_exposure: the paper gives 0.1; with our Adam on (a, b) that makes b jump by ~0.1 per step and the
    # exposure oscillation drags the pose (tests/test_registration.py scene: 1.2-1.6 cm per-view error and 3x
    # the residual at 200 iterations vs 0.03-0.1 cm with 0.01), so the default here is 0.01.
    lr_exposure: float = checked(0.01, POSITIVE)  # exposure a (log gain) and b (offset); paper 0.1, see above
    optimize_exposure: bool = True     # also estimate an affine exposure per view
    lr_decay: float = checked(1.0, POSITIVE)      # learning rates decay geometrically to lr·lr_decay at the end
    color_weight: float = checked(1.0, NON_NEGATIVE)  # L = color_weight·L1(colour) + depth_weight·L1(depth)
    depth_weight: float = checked(1.0, NON_NEGATIVE)  # ...
    alpha_power: float = checked(3.0, NON_NEGATIVE)  # pixel weight α^p (not differentiated; 0 = 0/1 valid mask)
    min_alpha: float = checked(0.0, between(0, 1, open_hi=True))  # pixels with α ≤ min_alpha get weight 0
    min_coverage: float = checked(0.2, FRACTION)  # a view fails if Σ weight < this × its valid-depth pixels
    image_downscale: int = checked(0, NON_NEGATIVE)  # integer downscale of the keyframe images before localising;
                                       # 0 = auto: the smallest factor giving a width <= max_image_width
    max_image_width: int = checked(320, at_least(1))  # auto downscale target (640x480 -> 320x240: measured 0.04 cm / 0.01 deg)
    check_every: int = checked(20, NON_NEGATIVE)  # read the best loss every N iterations (0 = never, no early stop)
    mode: str = checked("auto", one_of("auto", "eager", "capacity", "graph"))
                                       # "eager" | "capacity" | "graph" (CUDA graphs) | "auto": graph on CUDA
                                       # (both methods; lsw.slam.loop.registration.adam / gauss_newton)
    streams: bool = True               # graph/capacity on CUDA: one CUDA stream per view (views overlap)
    early_stop_rel: float = checked(0.0005, FRACTION)  # a view's plateau: its best loss improved < this fraction in N its
    plateau_lr_factor: float = checked(0.1, between(0, 1, open_lo=True))
                                       # at the first plateau the learning rates drop by this factor and the
                                       # view goes on (fine phase); at the next one it stops (1 = stop at once)
    max_residual: float = checked(0.5, POSITIVE)  # a view fits if its ε (weight-normalised loss) is ≤ this
    correspondence_distance: float = checked(0.05, POSITIVE)   # information matrix: max distance of a correspondence (m)
    information_max_points: int = checked(20000, NON_NEGATIVE)  # subsample P's centres for the information matrix (0 = all)
    min_correspondences: int = checked(100, NON_NEGATIVE)  # success: at least this many centre correspondences
    max_spread_deg: float = checked(5.0, NON_NEGATIVE)  # success: every used estimate within this of the fused rotation
    max_spread_m: float = checked(0.10, NON_NEGATIVE)   # ... and within this of the fused translation
    pose_rotation_weight: float = checked(0.5, NON_NEGATIVE)  # pair selection without descriptors: m per rad of view angle

    @classmethod
    def preset(cls, name: str, **overrides) -> "RegistrationConfig":
        """``loop.registration`` of the YAML preset ``name`` (lsw/configs: "synthetic", "replica",
        "tum", ...; "real" reads "tum": the paper's TUM / ScanNet / ScanNet++ rates), with
        ``overrides`` (field=value) applied."""
        preset = _REGISTRATION_PRESET_ALIASES.get(name, name)
        if preset not in _preset_names():
            raise ValueError(f"RegistrationConfig.preset: unknown preset {name!r} "
                             f"(known: {', '.join(sorted(_preset_names() + list(_REGISTRATION_PRESET_ALIASES)))})")
        return dataclasses.replace(load_config(preset).loop.registration, **overrides)


@dataclass
class LoopConfig:
    """Loop closure: detection, registration of Gaussian submaps, PGO and map correction (paper §3.2-3.4)."""
    enabled: bool = False    # loop detection, registration, PGO and map correction on finished submaps
    closure: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)


@dataclass
class RunConfig:
    """Input handling and outputs."""
    downscale: int = checked(1, at_least(1))     # integer image downscale before SLAM (rgb box filter, depth nearest)
    max_depth: float = checked(0.0, NON_NEGATIVE)  # depth beyond this [m] is treated as invalid (0 = keep all)
    seed: int = checked(0, NON_NEGATIVE)       # random seed of mapping (expansion samples)
    save_ply: bool = True   # write submaps/*.ply (standard 3DGS PLY)
    plot: bool = True       # write trajectory.png and report.html
    deterministic: bool = False   # CUDA: order-independent reductions instead of float atomics (loss sums, pose /
                                  # exposure gradients, per-Gaussian gradients): repeatable runs, some speed
                                  # cost (lsw.kernels.deterministic); no effect on the CPU (deterministic already)


# a ROS topic or frame name ('' = found by message type / layout); RealSense option topics hold spaces
ROS_NAME = Check(lambda v: v == "" or (len(v) <= 255 and all(c.isalnum() or c in "/_~-. " for c in v)),
                 "a ROS topic / frame name (letters, digits, / _ ~ - . or space; '' = found by type)")
_POSITIVE_OR_NULL = Check(lambda v: v is None or v > 0, "> 0 or null")
_FINITE_OR_NULL = Check(lambda v: v is None or math.isfinite(v), "a finite number or null")
_VECTOR3_OR_NULL = Check(lambda v: v is None or len(v) == 3, "a list of 3 numbers or null")
_CAMERA_CHOICE = Check(lambda v: bool(v.strip()), "'auto', 'registered' or a path to a color_camera.yaml")


@dataclass
class InputConfig:
    """How frames enter lsw: the colour-camera model of an unregistered RGB-D sensor (lsw.io.color_camera,
    docs/camera-model.md) and how a recording (ROS 1 / ROS 2 bag, RealSense SDK file) or a live camera
    becomes frames (lsw.io.recordings, lsw.io.realsense). An empty topic name: found by message type and layout."""
    color_camera: str = checked("auto", _CAMERA_CHOICE)   # "auto": the folder's color_camera.yaml, else the
                                       # loader's default (7-Scenes: the published estimate; others: registered);
                                       # "registered": colour and depth are one camera (the depth K); or a FILE
    color_fx: typing.Optional[float] = checked(None, _POSITIVE_OR_NULL)   # override the colour focal lengths [px]
    color_fy: typing.Optional[float] = checked(None, _POSITIVE_OR_NULL)   # ... fy (null: the loader's value)
    color_cx: typing.Optional[float] = checked(None, _FINITE_OR_NULL)     # ... and principal point [px]
    color_cy: typing.Optional[float] = checked(None, _FINITE_OR_NULL)     # ... cy (null: the loader's value)
    color_translation: typing.Optional[typing.List[float]] = checked(None, _VECTOR3_OR_NULL)  # ... and the
                                       # translation of T_color_depth [m] (depth -> colour coordinates)
    rgb_topic: str = checked("", ROS_NAME)          # sensor_msgs/Image or CompressedImage of the colour stream
    depth_topic: str = checked("", ROS_NAME)        # Image (16UC1 / 32FC1) or CompressedImage (compressedDepth)
    color_info_topic: str = checked("", ROS_NAME)   # sensor_msgs/CameraInfo of the colour stream
    depth_info_topic: str = checked("", ROS_NAME)   # sensor_msgs/CameraInfo of the depth stream
    gt_topic: str = checked("", ROS_NAME)           # ground truth: PoseStamped / PoseWithCovarianceStamped /
                                                    # Odometry / TransformStamped / TFMessage ("" = none)
    gt_frame: str = checked("", ROS_NAME)           # with a TF gt_topic: the child frame whose pose is the camera's
    max_dt: float = checked(0.02, POSITIVE)        # colour-depth pairing tolerance [s]
    stamp: str = checked("auto", one_of("auto", "header", "log"))  # pairing / frame / ground-truth times: "header"
                                       # stamps (capture time), "log" (receive) times, "auto": header if all have one
    gt_max_dt: float = checked(0.1, POSITIVE)      # ground truth: interpolate across gaps up to this [s]
    depth_scale: float = checked(0.0, NON_NEGATIVE)  # 16-bit depth units per metre (0: the recording's,
                                                     # RealSense depth units, else 1000 = millimetres)
    camera_width: int = checked(640, at_least(1))   # live camera (lsw run --camera): stream size and rate
    camera_height: int = checked(480, at_least(1))  # live camera: stream height [px]
    camera_fps: int = checked(30, at_least(1))      # live camera: frames per second asked of the SDK
    camera_align: bool = True          # live camera: depth aligned to colour by the SDK (rs.align); false: the
                                       # unregistered streams and their ColorCamera


@dataclass
class Config:
    """The whole SLAM configuration (one section per dataclass above)."""
    input: InputConfig = field(default_factory=InputConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    submaps: SubmapConfig = field(default_factory=SubmapConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    run: RunConfig = field(default_factory=RunConfig)
    name: str = "base"   # the preset name (the file name when the file does not set it)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def validate(self, source: str = "config") -> "Config":
        """Check every field (type, finiteness, range / choice, relations); returns self.
        Raises one ValueError naming the first bad dotted key."""
        return validate(self, source)


# Checks that relate two fields of one dataclass: (class, field, other field): field <= other field.
_RELATIONS = [
    (MappingConfig, "min_scale", "max_scale"),
]


def validate(cfg, source: str = "config", prefix: str = ""):
    """Validate a config dataclass instance (``Config`` or one of its sections) recursively: every
    field's type, float fields finite, the field's declared :class:`Check` and the relations in
    ``_RELATIONS``. Raises ``ValueError("<source>: <prefix><field> must be ..., got ...")``; returns cfg."""
    cls = type(cfg)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        typ = hints[f.name]
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(typ):
            if not isinstance(value, typ):
                raise ValueError(f"{source}: {key} must be a {typ.__name__}, got {value!r}")
            validate(value, source, key + ".")
            continue
        value = check_value(value, typ, key, source)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{source}: {key} must be a finite number, got {value!r}")
        check = f.metadata.get("check")
        if check is not None and not check(value):
            raise ValueError(f"{source}: {key} must be {check.text}, got {value!r}")
    for rcls, name, other in _RELATIONS:
        if rcls is cls and not getattr(cfg, name) <= getattr(cfg, other):
            raise ValueError(f"{source}: {prefix}{name} must be <= {prefix}{other} ({getattr(cfg, other)!r}), "
                             f"got {getattr(cfg, name)!r}")
    return cfg


# ----------------------------------------------------------------------------------------- loading

def config_from_dict(data: dict, source: str = "<dict>") -> Config:
    return validate(build_dataclass(Config, data, source), source)


def load_config(name_or_path="base", overrides=None) -> Config:
    """Load a preset by name (``tum``) or path, resolve ``inherit_from``, apply ``overrides``
    (a list of ``"section.key=value"`` strings). Raises ValueError/FileNotFoundError."""
    return resolve_config(name_or_path, overrides)[0]


def resolve_config(name_or_path="base", overrides=None) -> tuple:
    """(the Config of :func:`load_config`, {dotted key: where its value comes from}) for every key: the
    preset file that set it last along the ``inherit_from`` chain (a Path), ``"--set"`` for an override,
    or ``"default"`` (the dataclass default in this module) when no file sets it."""
    path = resolve_preset(name_or_path)
    data, files, _ = load_raw_sourced(path)
    if "name" not in data:
        data["name"], files["name"] = path.stem, path
    cfg = apply_overrides(config_from_dict(data, str(path)), overrides or [])
    sources = {k.key: files.get(k.key, "default") for k in config_keys()}
    for item in overrides or []:
        sources[item.split("=", 1)[0].strip()] = "--set"
    return cfg, sources


def config_keys() -> list:
    """:class:`lsw.config_support.KeyInfo` of every key of :class:`Config` (type, dataclass default, check,
    the comment beside it here), in declaration order."""
    return describe_fields(Config)


def apply_overrides(cfg: Config, overrides) -> Config:
    """Return a new Config with dotted ``key=value`` overrides applied (values via yaml.safe_load)."""
    data = cfg.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. mapping.iterations=50")
        key, raw = item.split("=", 1)
        key = key.strip()
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise ValueError(f"--set {item!r}: value is not valid YAML") from None
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" as a string
            try:
                value = float(value) if any(ch in value for ch in ".eE") else int(value)
            except ValueError:
                pass
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ValueError(f"--set {key}: unknown key {key!r}")
            node = node[p]
        if parts[-1] not in node or isinstance(node[parts[-1]], dict):
            raise ValueError(f"--set {key}: unknown key {key!r}")
        node[parts[-1]] = value
    return config_from_dict(data, "--set") if overrides else validate(cfg, "config")


def dump_config(cfg: Config) -> str:
    """YAML text of the resolved config (written next to run outputs)."""
    return yaml.safe_dump(cfg.to_dict(), sort_keys=False)
