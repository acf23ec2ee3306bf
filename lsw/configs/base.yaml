# Base preset: every key of lsw.config.Config with the TUM-RGBD values of the LoopSplat
# supplementary ("Per-dataset Hyperparameters", "Implementation Details"); other presets inherit it.
input:                     # how frames enter lsw: the colour camera (docs/camera-model.md), recordings and
                           # live cameras (docs/recordings.md; a topic "" = found by type / layout)
  color_camera: auto       # auto: the folder's color_camera.yaml, else the loader's default (7-Scenes: the
                           # published Kinect v1 colour camera; TUM, Replica, ScanNet(++): registered) |
                           # registered: colour and depth are one camera (the depth K) | a color_camera.yaml
  color_fx: null           # override the colour camera's focal lengths [px] (null: keep) ...
  color_fy: null
  color_cx: null           # ... its principal point [px] ...
  color_cy: null
  color_translation: null  # ... and the translation of T_color_depth [m], 3 numbers (depth -> colour coordinates)
  rgb_topic: ""            # colour: sensor_msgs/Image (rgb8, bgr8, mono8, ...) or CompressedImage (JPEG / PNG)
  depth_topic: ""          # depth: Image 16UC1 / 32FC1, or CompressedImage "compressedDepth"
  color_info_topic: ""     # sensor_msgs/CameraInfo of the colour camera
  depth_info_topic: ""     # sensor_msgs/CameraInfo of the depth camera (the SLAM camera)
  gt_topic: ""             # ground truth (PoseStamped, PoseWithCovarianceStamped, Odometry, TransformStamped, TF)
  gt_frame: ""             # with a TF ground-truth topic: the child frame to use
  max_dt: 0.02             # colour-depth pairing tolerance [s]
  stamp: auto              # time base of pairing, frame times and ground truth: header (each message's
                           # header.stamp, the capture time) | log (the recorder's receive time) | auto:
                           # header when every colour and depth message has a non-zero stamp, else log
  gt_max_dt: 0.1           # ground truth interpolated to frame times across gaps up to this [s]
  depth_scale: 0.0         # 16-bit depth units per metre; 0: RealSense depth units from the file, else 1000 (mm)
  camera_width: 640        # lsw run --camera realsense: stream size and frame rate
  camera_height: 480
  camera_fps: 30
  camera_align: true       # live camera: depth aligned to colour by the SDK (rs.align)
tracking:
  iterations: 200          # iter_t
  lambda_color: 0.6        # λ_c
  lr_rotation: 0.002       # l_r
  lr_translation: 0.01     # l_t
  lr_final_factor: 1.0     # constant learning rates (paper); < 1: exponential decay (lsw option)
  inlier_factor: 50.0      # M_in: drop depth errors > 50× median
  inlier_refresh_every: 0  # inlier mask from the initial render only
  # M_a = α³ soft alpha mask: always applied by lsw.kernels.tracking_loss
  reinit_loss_ratio: 50.0  # re-initialise with RGB-D odometry when init loss > 50× running average
  reinit_with_odometry: true
  first_pose_from_gt: false  # the first camera is the origin: no ground truth inside SLAM (ATE aligns rigidly)
  cuda_graph: true         # CUDA only: one tracking iteration captured as a CUDA graph and replayed (lsw option)
  jump_residual_ratio: 4.0  # lsw: report a tracking failure when the median depth residual > 4x its running level
  # Gauss-Newton tracking, frustum culling, failure recovery (lsw options)
  method: adam             # adam: the paper's Adam through the rasteriser (iterations, lr_*) | gn: Gauss-Newton (gn_*)
  gn_levels: 3             # gn: pyramid levels (factor 2 each)
  gn_min_width: 40         # gn: the coarsest level is at least this wide (pixels, >= 8)
  gn_iterations: 10        # gn: evaluations (renders) per pyramid level, at most
  gn_tol: 1.0e-4           # gn: a level ends when a step is below this (m and rad)
  gn_evaluate_converged: false  # gn: true: a step below gn_tol is rendered before the level ends (false: it
                               #     is taken unevaluated, one render less: ~20 % of the finest-level renders)
  gn_damping: 1.0e-4       # gn: initial Levenberg-Marquardt damping (x diag H)
  gn_min_decrease: 1.0e-3  # gn: a level also ends when a kept step lowers the cost by less than this (relative)
  gn_max_rejections: 1     # gn: ... or after this many rejected steps in a row (1: at the damping above, a retry
                           #     at 10x lambda is nearly the same step; measured: 0 of 118 retries kept on the
                           #     small loop and the 7-Scenes frames, 3 of 307 at 64x48, each gaining < 0.5 %)
  gn_huber_color: 0.05     # gn: Huber threshold of the colour residual (0: least squares)
  gn_huber_depth: 0.02     # gn: Huber threshold of the depth residual (m)
  gn_max_depth_step: 0.05  # gn: no depth residual across a step > this x depth between neighbours
  gn_exposure: false       # gn: also estimate a per-frame affine exposure
  gn_depth_residual: blended  # gn: blended (D − O_d, the rendered depth the paper's loss uses) | surface (D / A − O_d)
  gn_depth_noise: constant    # gn: constant | z2 (depth residuals / (O_d / median O_d)², structured-light noise)
  cull: false              # render only the Gaussians that can reach the predicted frustum (fast.yaml: on)
  cull_margin: 0.1         # fraction of the image size added around the predicted frustum
  recovery: false          # on a detected tracking failure re-localise, else start a new submap (fast.yaml: on)
  fail_loss_ratio: 0.0     # gn: a failure when the final loss > this x its running level (0: off; fast.yaml: 3)
  depth_only_retry: false  # gn, recovery: a frame still failed after the odometry retry is aligned on depth alone
  depth_only_residual_ratio: 1.5  # ... kept only if its median depth residual <= this x the running level
mapping:
  keyframe_every: 1        # Gaussian-SLAM configs/TUM_RGBD/tum_rgbd.yaml map_every
  iterations: 100          # iter_m
  new_submap_iterations: 100
  newest_fraction: 0.4     # ≥ 40 % of the iterations on the newest keyframe
  alpha_threshold: 0.98    # α_thre
  depth_error_factor: 40.0
  samples_per_keyframe: 30000   # M_k
  new_submap_samples: 100000    # Gaussian-SLAM new_submap_points_num
  min_distance: 0.01       # ρ = 1 cm
  min_scale: 0.0005
  max_scale: 0.1
  opacity_init: 0.5
  prune_opacity: 0.5       # o_thre
  lambda_color: 1.0
  lambda_depth: 1.0
  lambda_reg: 1.0
  lambda_ssim: 0.2
  # Gaussian-SLAM learning rates: VladimirYugay/Gaussian-SLAM src/entities/arguments.py
  # (position_lr_init 0.0001, scaling_lr 0.005, rotation_lr 0.001, opacity_lr 0.05, feature_lr 0.0025)
  lr_means: 0.0001
  lr_log_scales: 0.005
  lr_quats: 0.001
  lr_opacity: 0.05
  lr_colors: 0.0025
  cuda_graph: true         # CUDA only: one mapping iteration captured as a CUDA graph per update (lsw option)
  # keyframe selection, early stop, overlap with tracking (lsw options)
  keyframe_selection: every     # every: a keyframe every keyframe_every frames | motion: also when the camera
                                # moved > keyframe_translation / keyframe_rotation_deg from the last keyframe
  keyframe_translation: 0.05    # motion selection: m
  keyframe_rotation_deg: 5.0    # motion selection: degrees
  early_stop_window: 0     # 0 = off; N: stop when the loss over the last N iterations fell < early_stop_rel
  early_stop_rel: 0.01     # relative loss decrease that keeps mapping going (with early_stop_window)
  neighbour_search: auto   # the expansion's rho test / initial scales: kdtree (SciPy, host) | grid (Warp hash grids,
                           # device) — the same Gaussians; auto: grid on CUDA, kdtree on the CPU (lsw option)
  overlap: false           # mapping overlaps tracking: the update of a keyframe (not a submap's first) runs on its
                           # own CUDA stream and a worker thread while the next frames are tracked on the old map
  overlap_frames: 3        # ... and is swapped in before tracking frame keyframe + overlap_frames (or earlier:
                           # the next keyframe, a submap's end); fixed in frames, so runs do not depend on timing
submaps:
  trigger: motion          # d_thre / θ_thre from the submap's first keyframe
  translation_threshold: 0.5
  rotation_threshold_deg: 50.0
  interval: 50
  max_keyframe_side: 640
  carry_over: false        # lsw: seed a new submap with the finished one's Gaussians on the surface its first keyframe sees
loop:
  enabled: false
run:
  downscale: 1
  max_depth: 0.0
  seed: 0
  save_ply: true
  plot: true
  deterministic: false     # CUDA: repeatable runs (ordered / fixed-point reductions, no float atomics); CPU: always
