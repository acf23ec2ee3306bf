# lsw's synthetic loop scene (lsw.io.synthetic: exact ground-truth poses, rendered RGB-D with
# Kinect-like noise, ~3.7 cm and ~1.6° per frame): TUM tracking weights and learning rates (the
# Replica rates, l_r 0.0002 / l_t 0.002, are tuned for Replica's much smaller per-frame motion and
# cannot follow this trajectory within iter_t), keyframe every 5 frames, o_thre 0.1 (rendered data).
inherit_from: base.yaml
tracking:
  iterations: 100
  lr_rotation: 0.003       # measured on the small scene (160×120): constant TUM rates jitter by
  lr_translation: 0.005    # ~1–3 cm around the optimum; these with a 10× decay settle (1.4 cm vs 2.6 cm
  lr_final_factor: 0.1     # after frame 1 at 160×120); lsw options, not paper values
mapping:
  keyframe_every: 5
  prune_opacity: 0.1
loop:
  enabled: true
  closure:              # rendered data: the Replica loop-closure values
    min_interval: 2
    overlap_tau: 0.1
    overlap_min: 0.1
  registration:
    lr_rotation: 0.003
    lr_translation: 0.001
