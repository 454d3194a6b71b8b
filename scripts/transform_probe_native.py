"""The 16-byte-load variant of transform_probe's corner-quad gather, in its own Warp module so that a
CUDA compile failure of the native snippet leaves the other variants measurable."""

import warp as wp

from transform_probe import K_quads_trilerp, quad_index, tiled_point

_LOAD_QUAD = """
#if defined(__CUDA_ARCH__)
    const float4 v = __ldg(reinterpret_cast<const float4*>(q.data) + idx);
    return wp::vec_t<4, float>(v.x, v.y, v.z, v.w);
#else
    const float* p = reinterpret_cast<const float*>(q.data) + 4 * idx;
    return wp::vec_t<4, float>(p[0], p[1], p[2], p[3]);
#endif
"""


@wp.func_native(_LOAD_QUAD)
def load_quad(q: wp.array(dtype=float), idx: int) -> wp.vec4: ...


@wp.kernel
def gather_quad128_k(qflat: wp.array(dtype=float), brick: int, pose: wp.array2d(dtype=float), lo: float, h: float,
                     m: int, out: wp.array2d(dtype=float)):
    """gather_quad_k with explicit 16-byte loads (float4 __ldg): a wp.vec4 is only 4-byte aligned,
    so plain vec4 reads may compile to four 4-byte loads."""
    b, t = wp.tid()
    n, u0, u1, u2 = tiled_point(b, t, pose, lo, h, m)
    a = int(u0)
    c = int(u1)
    e = int(u2)
    lo4 = load_quad(qflat, quad_index(a, c, e, m, brick))
    hi4 = load_quad(qflat, quad_index(a + 1, c, e, m, brick))
    out[b, n] = K_quads_trilerp(lo4, hi4, u0 - float(a), u1 - float(c), u2 - float(e))


@wp.kernel
def tex_linear_k(tex: wp.Texture3D, pose: wp.array2d(dtype=float), lo: float, h: float, m: int,
                 out: wp.array2d(dtype=float)):
    """Hardware trilinear filtering of a 3D texture (unnormalised coordinates, texel centres at
    i + 0.5; the data's axes (0, 1, 2) are the texture's (z, y, x)). Approximate: the hardware
    interpolates with 8-bit fractional weights."""
    b, t = wp.tid()
    n, u0, u1, u2 = tiled_point(b, t, pose, lo, h, m)
    out[b, n] = wp.texture_sample(tex, wp.vec3f(u2 + 0.5, u1 + 0.5, u0 + 0.5), dtype=float)


@wp.kernel
def tex_point8_k(tex: wp.Texture3D, pose: wp.array2d(dtype=float), lo: float, h: float, m: int,
                 out: wp.array2d(dtype=float)):
    """Eight point-filtered texture fetches (exact node values through the texture cache's
    3D-local layout), interpolated in float32 as the production kernel does."""
    b, t = wp.tid()
    n, u0, u1, u2 = tiled_point(b, t, pose, lo, h, m)
    a = int(u0)
    c = int(u1)
    e = int(u2)
    x = float(e) + 0.5
    y = float(c) + 0.5
    z = float(a) + 0.5
    lo4 = wp.vec4(wp.texture_sample(tex, wp.vec3f(x, y, z), dtype=float),
                  wp.texture_sample(tex, wp.vec3f(x + 1.0, y, z), dtype=float),
                  wp.texture_sample(tex, wp.vec3f(x, y + 1.0, z), dtype=float),
                  wp.texture_sample(tex, wp.vec3f(x + 1.0, y + 1.0, z), dtype=float))
    hi4 = wp.vec4(wp.texture_sample(tex, wp.vec3f(x, y, z + 1.0), dtype=float),
                  wp.texture_sample(tex, wp.vec3f(x + 1.0, y, z + 1.0), dtype=float),
                  wp.texture_sample(tex, wp.vec3f(x, y + 1.0, z + 1.0), dtype=float),
                  wp.texture_sample(tex, wp.vec3f(x + 1.0, y + 1.0, z + 1.0), dtype=float))
    out[b, n] = K_quads_trilerp(lo4, hi4, u0 - float(a), u1 - float(c), u2 - float(e))


def textures(phi_np, device):
    """(linear, point) 3D textures of a (64, 64, 64) float32 volume, unnormalised coordinates."""
    lin = wp.Texture3D(phi_np, filter_mode=wp.TextureFilterMode.LINEAR, normalized_coords=False, device=device)
    pt = wp.Texture3D(phi_np, filter_mode=wp.TextureFilterMode.CLOSEST, normalized_coords=False, device=device)
    return lin, pt
