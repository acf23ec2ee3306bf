# A 2-core CPU on real 640x480 RGB-D (TUM-like sensors): the fast front end (tum = tum-paper + fast.yaml)
# working internally at 160x120 (run.downscale 4), 30 mapping iterations per keyframe and fewer new
# Gaussians per keyframe. lsw settings for speed, not paper values.
inherit_from: tum.yaml
run:
  downscale: 4
mapping:
  overlap: false          # measured on this CPU (bench_results/accuracy_cpu_preset_with_overlap_cpu.json): with the
                          # fast presets' overlap the real frames got 3.46 cm Sim(3) vs KinectFusion (3.21 without),
                          # no faster on 2 cores
  iterations: 30
  new_submap_iterations: 60
  samples_per_keyframe: 6000
  new_submap_samples: 15000
