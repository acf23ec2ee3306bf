"""Submap registration by keyframe localisation (Gauss-Newton or Adam) and fusion."""
