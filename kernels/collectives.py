"""Warp-level (32-lane) collectives for kernels whose lanes cooperate on CUDA.

Each is a native snippet: on CUDA it uses the warp intrinsics over all 32 lanes,
so every lane of the warp must reach the call (launch sizes that are multiples
of 32, no lane returning early); on CPU, where Warp runs one thread at a time,
a "warp" is that one thread and each collective returns its own input. Kernels
written against these run unchanged on both.
"""

import warp as wp

__all__ = ["WARP_LANES", "warp_sum", "group_sum", "group_min", "warp_max", "warp_any", "warp_leader", "order_key",
           "key_distance", "key_index"]

WARP_LANES = 32  # lanes of a CUDA warp, the width the snippets below reduce over (1 on CPU)

_SUM = """
#if defined(__CUDA_ARCH__)
    auto s = x;
    for (int offset = 16; offset > 0; offset >>= 1)
        s += __shfl_xor_sync(0xffffffffu, s, offset);
    return s;
#else
    return x;
#endif
"""


@wp.func_native(_SUM)
def warp_sum(x: wp.float32) -> wp.float32:
    """Sum of x over the lanes of the calling warp."""
    ...


@wp.func_native(_SUM)
def warp_sum(x: wp.float64) -> wp.float64:  # noqa: F811 (float64 overload)
    """Sum of x over the lanes of the calling warp."""
    ...


# The shuffle mask of the aligned group of ``width`` lanes holding the calling lane: only the
# group's own lanes take part, so a partial last warp of a launch is fine as long as it holds
# whole groups.
_GROUP_MASK = """
    const unsigned lane = threadIdx.x & 31u;
    const unsigned mask = width >= 32 ? 0xffffffffu : ((1u << width) - 1u) << (lane & ~(unsigned)(width - 1));
"""

_GROUP_SUM = """
#if defined(__CUDA_ARCH__)""" + _GROUP_MASK + """
    auto s = x;
    for (int offset = width >> 1; offset > 0; offset >>= 1)
        s += __shfl_xor_sync(mask, s, offset);
    return s;
#else
    return x;
#endif
"""


@wp.func_native(_GROUP_SUM)
def group_sum(x: wp.float32, width: int) -> wp.float32:
    """Sum of x over the aligned group of ``width`` (a power of two <= 32) adjacent lanes
    holding the calling lane; on CPU, where each thread is its own group, x."""
    ...


@wp.func_native(_GROUP_SUM)
def group_sum(x: wp.float64, width: int) -> wp.float64:  # noqa: F811 (float64 overload)
    """Sum of x over the aligned group of ``width`` (a power of two <= 32) adjacent lanes
    holding the calling lane; on CPU, where each thread is its own group, x."""
    ...


@wp.func_native(_GROUP_SUM)
def group_sum(x: int, width: int) -> int:  # noqa: F811 (int overload)
    """Sum of x over the aligned group of ``width`` (a power of two <= 32) adjacent lanes
    holding the calling lane; on CPU, where each thread is its own group, x."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)""" + _GROUP_MASK + """
    unsigned long long m = x;
    for (int offset = width >> 1; offset > 0; offset >>= 1) {
        const unsigned long long other = __shfl_xor_sync(mask, m, offset);
        m = other < m ? other : m;
    }
    return m;
#else
    return x;
#endif
""")
def group_min(x: wp.uint64, width: int) -> wp.uint64:
    """Minimum of x over the aligned group of ``width`` (a power of two <= 32) adjacent lanes
    holding the calling lane; on CPU, x."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    int m = x;
    for (int offset = 16; offset > 0; offset >>= 1)
        m = max(m, __shfl_xor_sync(0xffffffffu, m, offset));
    return m;
#else
    return x;
#endif
""")
def warp_max(x: int) -> int:
    """Maximum of x over the lanes of the calling warp."""
    ...


@wp.func_native("""
    // A float >= 0 orders like its bit pattern, so (distance bits, index) orders by distance, then index.
    union { float f; unsigned int u; } bits;
    bits.f = d;
    return ((unsigned long long)bits.u << 32) | (unsigned int)i;
""")
def order_key(d: wp.float32, i: int) -> wp.uint64:
    """A key ordering (d, i) pairs with d >= 0 (not NaN) by d, then i (i >= 0)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __any_sync(0xffffffffu, x);
#else
    return x;
#endif
""")
def warp_any(x: int) -> int:
    """Nonzero where x is nonzero on any lane of the calling warp."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return (threadIdx.x & 31) == 0 ? 1 : 0;
#else
    return 1;
#endif
""")
def warp_leader() -> int:
    """1 on the warp's first lane (on CPU: on every thread, each its own warp)."""
    ...


@wp.func_native("""
    union { float f; unsigned int u; } bits;
    bits.u = (unsigned int)(key >> 32);
    return bits.f;
""")
def key_distance(key: wp.uint64) -> wp.float32:
    """The d of ``order_key(d, i)``."""
    ...


@wp.func
def key_index(key: wp.uint64) -> int:
    """The i of ``order_key(d, i)``."""
    return int(key & wp.uint64(0xFFFFFFFF))
