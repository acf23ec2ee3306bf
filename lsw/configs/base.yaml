# Base preset: every key of lsw.io.config.Config with the TUM-RGBD values of the LoopSplat
# supplementary ("Per-dataset Hyperparameters", "Implementation Details"); other presets inherit it.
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
  first_pose_from_gt: true
  cuda_graph: true         # CUDA only: one tracking iteration captured as a CUDA graph and replayed (lsw option)
  jump_residual_ratio: 4.0  # lsw: report a tracking failure when the median depth residual > 4x its running level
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
submaps:
  trigger: motion          # d_thre / θ_thre from the submap's first keyframe
  translation_threshold: 0.5
  rotation_threshold_deg: 50.0
  interval: 50
  max_keyframe_side: 640
loop:
  enabled: false
run:
  downscale: 1
  max_depth: 0.0
  seed: 0
  save_ply: true
  plot: true
