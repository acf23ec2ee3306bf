# ScanNet++ (LoopSplat supplementary): λ_c 0.5, l_r 0.002, l_t 0.01, iter_t 300, iter_m 500, M_k 100K,
# o_thre 0.5, a new submap every 100 frames, ICP re-initialisation at 50× the running loss;
# keyframe every 2 frames (Gaussian-SLAM scannetpp.yaml map_every).
inherit_from: base.yaml
tracking:
  iterations: 300
  lambda_color: 0.5
mapping:
  keyframe_every: 2
  iterations: 500
  new_submap_iterations: 500
  samples_per_keyframe: 100000
  new_submap_samples: 400000
submaps:
  trigger: interval
  interval: 100
loop:
  enabled: true
  closure:
    min_interval: 1     # interval_min, ScanNet++
    self_similarity_percentile: 33.0
