"""Front end: frame-to-model tracking, keyframe mapping, their device steps, RGB-D odometry."""
