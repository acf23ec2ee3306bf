"""Evaluation: metrics, submap merge, TSDF mesh, keyframe rendering, the report and its plots."""
