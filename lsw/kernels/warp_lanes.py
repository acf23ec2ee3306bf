"""Warp-level intrinsics for the per-pixel compositing kernels (composite_pixel.py, composite_staged.py).

Native CUDA snippets guarded by ``__CUDA_ARCH__``: on the CPU (where Warp runs the threads of a kernel one
after another) every thread is its own "warp" (sum = its value, lane 0, width 1, vote = its flag, broadcast =
its own value), so the kernels that use them are exact there too and the CPU tests (``tile_major=False``)
cover them.
"""
from __future__ import annotations

import warp as wp


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)(threadIdx.x & 31);
#else
return 0;
#endif
""")
def lane_id() -> int:
    """Lane of the calling thread in its CUDA warp (0 on the CPU)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __any_sync(0xffffffffu, p);
#else
return p;
#endif
""")
def warp_any(p: int) -> int:
    """Nonzero if p is nonzero on any lane of the warp (must be called by all 32 lanes)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __reduce_max_sync(0xffffffffu, x);
#else
return x;
#endif
""")
def warp_max(x: int) -> int:
    """Maximum of x over the warp (must be called by all 32 lanes)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
for (int o = 16; o > 0; o >>= 1) {
    a.c[0] += __shfl_xor_sync(0xffffffffu, a.c[0], o);
    a.c[1] += __shfl_xor_sync(0xffffffffu, a.c[1], o);
    a.c[2] += __shfl_xor_sync(0xffffffffu, a.c[2], o);
    a.c[3] += __shfl_xor_sync(0xffffffffu, a.c[3], o);
}
#endif
return a;
""")
def warp_sum4(a: wp.vec4) -> wp.vec4:
    """Component-wise sum of a over the warp, on every lane (must be called by all 32 lanes)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
for (int o = 16; o > 0; o >>= 1) {
    a.c[0] += __shfl_xor_sync(0xffffffffu, a.c[0], o);
    a.c[1] += __shfl_xor_sync(0xffffffffu, a.c[1], o);
    a.c[2] += __shfl_xor_sync(0xffffffffu, a.c[2], o);
}
#endif
return a;
""")
def warp_sum3(a: wp.vec3) -> wp.vec3:
    """Component-wise sum of a over the warp, on every lane (must be called by all 32 lanes)."""
    ...



@wp.func_native("""
#if defined(__CUDA_ARCH__)
return 32;
#else
return 1;
#endif
""")
def warp_width() -> int:
    """Threads per warp: 32 on CUDA, 1 on the CPU."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __all_sync(0xffffffffu, p);
#else
return p;
#endif
""")
def warp_all(p: int) -> int:
    """Nonzero if p is nonzero on every lane of the warp (must be called by all 32 lanes)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
a.c[0] = __shfl_sync(0xffffffffu, a.c[0], src);
a.c[1] = __shfl_sync(0xffffffffu, a.c[1], src);
a.c[2] = __shfl_sync(0xffffffffu, a.c[2], src);
a.c[3] = __shfl_sync(0xffffffffu, a.c[3], src);
#endif
return a;
""")
def warp_bcast4(a: wp.vec4, src: int) -> wp.vec4:
    """Lane src's a, on every lane (must be called by all 32 lanes)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __shfl_sync(0xffffffffu, x, src);
#else
return x;
#endif
""")
def warp_bcast_int(x: int, src: int) -> int:
    """Lane src's x, on every lane (must be called by all 32 lanes)."""
    ...
