# Replica (LoopSplat supplementary): λ_c 0.95, l_r 0.0002, l_t 0.002, iter_t 60, iter_m 100,
# all candidate points (M_k = all), o_thre 0.1; keyframe every 5 frames (Gaussian-SLAM replica.yaml map_every).
inherit_from: base.yaml
tracking:
  iterations: 60
  lambda_color: 0.95
  lr_rotation: 0.0002
  lr_translation: 0.002
mapping:
  keyframe_every: 5
  samples_per_keyframe: -1
  new_submap_samples: -1
  prune_opacity: 0.1
loop:
  enabled: true
  closure:              # supplementary loop-closure table, Replica column
    min_interval: 2
    overlap_tau: 0.1
    overlap_min: 0.1
  registration:
    lr_rotation: 0.003
    lr_translation: 0.001
