# ScanNet (LoopSplat supplementary): λ_c 0.6, l_r 0.002, l_t 0.01, iter_t 200, iter_m 100, M_k 30K,
# o_thre 0.5, a new submap every 50 frames (no motion heuristic).
inherit_from: base.yaml
submaps:
  trigger: interval
  interval: 50
loop:
  enabled: true
  closure:
    min_interval: 3     # interval_min, ScanNet
