# `lsw demo`: the "small" synthetic loop scene (160×120, 60 frames) on a 2-core CPU in < 5 minutes
# (measured: 100–120 s on the 2-core machine, ATE 1.4 cm): full resolution, fewer iterations than the
# paper, at most 6K new Gaussians per keyframe (12K for a new submap), learning rates decayed 10× over
# each tracking run (lsw option) so that 60 iterations settle; loop closure on. For a quicker look:
# `lsw demo --set run.downscale=2` (80×60, about 35 s, ATE 3.8 cm).
inherit_from: synthetic.yaml
tracking:
  iterations: 60
mapping:
  keyframe_every: 5
  iterations: 40
  new_submap_iterations: 80
  samples_per_keyframe: 6000
  new_submap_samples: 12000
submaps:                 # the small loop stays within ~0.5 m / 45° of its start: smaller
  translation_threshold: 0.25   # thresholds so the demo shows several submaps
  rotation_threshold_deg: 20.0
run:
  downscale: 1
loop:
  enabled: true            # detection / 3DGS registration / PGO over the 5 submaps (+~6 s)
