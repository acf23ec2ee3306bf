"""The SLAM algorithm as plain Python over lsw.kernels ops and NumPy/SciPy (no file I/O here)."""
