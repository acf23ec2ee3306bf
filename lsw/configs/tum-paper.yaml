# TUM-RGBD (LoopSplat supplementary): λ_c 0.6, l_r 0.002, l_t 0.01, iter_t 200, iter_m 100,
# M_k 30K, o_thre 0.5, motion-triggered submaps; loop: lr_rot 0.015, lr_trans 0.005, overlap 0.2, interval_min 4.
inherit_from: base.yaml
loop:
  enabled: true
