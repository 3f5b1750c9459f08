"""Tile-based 3D Gaussian Splatting rasteriser.

Stages (each a kernel, launched in order by ``warpgs.render``):

1. ``project_kernel``: per (camera, Gaussian) pair: 3D covariance from quaternion
   and scale, EWA projection to a 2D conic with the 0.3 px low-pass dilation,
   SH colour from the camera centre, depth, and the tiles its opacity-aware
   footprint (where alpha >= 1/255, at most 3.33 sigma) touches. Plain straight-line
   code: its adjoint is Warp's generated one (no run-time-length loop in it).
2. ``tile_keys_kernel``: one (image tile << 32 | depth bits) key per
   pair-tile intersection, then ``wp.utils.radix_sort_pairs``.
3. ``tile_ranges_kernel``: each tile's [start, end) in the sorted list.
4. ``rasterize_forward_kernel``: per pixel (launched tile by tile, so a warp's
   lanes share a tile), front-to-back alpha compositing over its tile's list (alpha = min(0.99, o G),
   skipped below 1/255, stop before transmittance falls under 1e-4); optionally the per-object maximum of each
   Gaussian's contribution alpha T to the label masks (paper Sec. 3.4). On the CPU,
   ``rasterize_forward_cpu_kernel`` does the same per pixel without the block's batches.
5. ``rasterize_backward_kernel``: hand-written adjoint of stage 4, walking
   each tile's list back to front in the same shared-memory batches, gradients summed
   over each warp before the atomics.

Pixel (u, v) covers [u, u+1) x [v, v+1); its centre is (u + 0.5, v + 0.5).
"""

import warp as wp

from ..utils import conventions
from .collectives import warp_any, warp_leader, warp_max, warp_sum

__all__ = ["TILE_SIZE", "NEAR_PLANE", "project_kernel", "tile_keys_kernel", "tile_ranges_kernel",
           "rasterize_forward_kernel", "rasterize_forward_cpu_kernel", "rasterize_backward_kernel"]

TILE_SIZE = wp.constant(16)
NEAR_PLANE = wp.constant(0.01)  # [m] Gaussians closer to (or behind) the camera are culled
ALPHA_MIN = wp.constant(1.0 / 255.0)
ALPHA_MAX = wp.constant(0.99)
T_MIN = wp.constant(1.0e-4)
DEPTH_MIN_ALPHA = wp.constant(1.0e-6)  # expected depth is 0 where less is drawn
LOW_PASS = wp.constant(0.3)  # [px^2] added to the 2D covariance (anti-aliasing dilation)
FOV_CLAMP = wp.constant(1.3)  # Jacobian evaluated inside 1.3x the field of view, as 3DGS does

SH_C0 = wp.constant(conventions.SH_C0)
SH_C1 = wp.constant(0.4886025119029199)


@wp.func
def sh_to_rgb(sh: wp.array2d(dtype=wp.vec3), g: int, degree: int, d: wp.vec3):
    """Real SH colour (degree 0..3) along unit direction d, + 0.5 offset, clamped at 0 (3DGS)."""
    c = SH_C0 * sh[g, 0]
    if degree > 0:
        x = d[0]
        y = d[1]
        z = d[2]
        c = c - SH_C1 * y * sh[g, 1] + SH_C1 * z * sh[g, 2] - SH_C1 * x * sh[g, 3]
        if degree > 1:
            xx = x * x
            yy = y * y
            zz = z * z
            c = (c + 1.0925484305920792 * x * y * sh[g, 4] - 1.0925484305920792 * y * z * sh[g, 5]
                 + 0.31539156525252005 * (2.0 * zz - xx - yy) * sh[g, 6]
                 - 1.0925484305920792 * x * z * sh[g, 7] + 0.5462742152960396 * (xx - yy) * sh[g, 8])
            if degree > 2:
                c = (c - 0.5900435899266435 * y * (3.0 * xx - yy) * sh[g, 9]
                     + 2.890611442640554 * x * y * z * sh[g, 10]
                     - 0.4570457994644658 * y * (4.0 * zz - xx - yy) * sh[g, 11]
                     + 0.3731763325901154 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[g, 12]
                     - 0.4570457994644658 * x * (4.0 * zz - xx - yy) * sh[g, 13]
                     + 1.445305721320277 * z * (xx - yy) * sh[g, 14]
                     - 0.5900435899266435 * x * (xx - 3.0 * yy) * sh[g, 15])
    c = c + wp.vec3(0.5, 0.5, 0.5)
    return wp.vec3(wp.max(c[0], 0.0), wp.max(c[1], 0.0), wp.max(c[2], 0.0))


@wp.func
def quat_wxyz_to_matrix(q: wp.vec4):
    """Rotation matrix of the (unnormalised) quaternion w, x, y, z."""
    u = wp.normalize(q)
    w = u[0]
    x = u[1]
    y = u[2]
    z = u[3]
    return wp.mat33(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
                    2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
                    2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


@wp.kernel
def project_kernel(
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
    log_scales: wp.array(dtype=wp.vec3),
    logit_opacities: wp.array(dtype=float),
    sh: wp.array2d(dtype=wp.vec3),
    w2c: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.vec4),
    centers: wp.array(dtype=wp.vec3),
    scene_start: wp.array(dtype=int),
    scene_count: wp.array(dtype=int),
    sh_degree: int,
    width: int,
    height: int,
    pairs_per_camera: int,
    mean2d: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    color: wp.array(dtype=wp.vec3),
    opacity: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    tile_rect: wp.array(dtype=wp.vec4i),
    tile_count: wp.array(dtype=int),
):
    """Pair p = c * pairs_per_camera + j: camera c and Gaussian scene_start[c] + j of the
    scene camera c renders (the per-pair outputs are flat, as the compositing reads them).
    Null ``scene_start`` / ``scene_count`` (shape 0): one scene, every camera renders all means.

    Every pair's ``tile_count`` is written (0 when culled); the other outputs only for the
    pairs that touch a tile, the only ones later stages read, so none needs zeroing."""
    p = wp.tid()
    c = p // pairs_per_camera
    j = p - c * pairs_per_camera
    num_tiles = int(0)
    g = j
    count = means.shape[0]
    if scene_count.shape[0] > 0:
        g = scene_start[c] + j
        count = scene_count[c]
    if j < count:
        T = w2c[c]
        R = wp.mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])
        pc = R * means[g] + wp.vec3(T[0, 3], T[1, 3], T[2, 3])
        if pc[2] > NEAR_PLANE:
            k = intrinsics[c]
            fx = k[0]
            fy = k[1]
            inv_z = 1.0 / pc[2]
            lim_x = FOV_CLAMP * 0.5 * float(width) / fx
            lim_y = FOV_CLAMP * 0.5 * float(height) / fy
            tx = wp.clamp(pc[0] * inv_z, -lim_x, lim_x)
            ty = wp.clamp(pc[1] * inv_z, -lim_y, lim_y)
            J = wp.mat33(fx * inv_z, 0.0, -fx * tx * inv_z, 0.0, fy * inv_z, -fy * ty * inv_z, 0.0, 0.0, 0.0)
            ls = log_scales[g]
            M = quat_wxyz_to_matrix(quats[g]) * wp.diag(wp.vec3(wp.exp(ls[0]), wp.exp(ls[1]), wp.exp(ls[2])))
            JW = J * R
            cov = JW * (M * wp.transpose(M)) * wp.transpose(JW)
            a = cov[0, 0] + LOW_PASS
            b = cov[0, 1]
            d = cov[1, 1] + LOW_PASS
            det = a * d - b * b
            o = 1.0 / (1.0 + wp.exp(-logit_opacities[g]))
            if det > 0.0 and o > ALPHA_MIN:
                inv_det = 1.0 / det
                mx = fx * pc[0] * inv_z + k[2]
                my = fy * pc[1] * inv_z + k[3]
                mean2d[p] = wp.vec2(mx, my)
                conic[p] = wp.vec3(d * inv_det, -b * inv_det, a * inv_det)
                opacity[p] = o
                depth[p] = pc[2]
                color[p] = sh_to_rgb(sh, g, sh_degree, wp.normalize(means[g] - centers[c]))
                # Bounding box of the ellipse where alpha = o exp(-r^2 / 2) stays >= 1/255.
                r2 = 2.0 * wp.log(o / ALPHA_MIN)
                ex = wp.sqrt(a * r2)
                ey = wp.sqrt(d * r2)
                tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
                tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
                fts = float(TILE_SIZE)
                x0 = int(wp.clamp(wp.floor((mx - ex) / fts), 0.0, float(tiles_x)))
                x1 = int(wp.clamp(wp.floor((mx + ex) / fts) + 1.0, 0.0, float(tiles_x)))
                y0 = int(wp.clamp(wp.floor((my - ey) / fts), 0.0, float(tiles_y)))
                y1 = int(wp.clamp(wp.floor((my + ey) / fts) + 1.0, 0.0, float(tiles_y)))
                if x1 > x0 and y1 > y0:
                    tile_rect[p] = wp.vec4i(x0, y0, x1, y1)
                    num_tiles = (x1 - x0) * (y1 - y0)
    tile_count[p] = num_tiles


@wp.kernel(enable_backward=False)
def tile_keys_kernel(
    tile_rect: wp.array(dtype=wp.vec4i),
    tile_end: wp.array(dtype=wp.int64),
    tile_count: wp.array(dtype=int),
    depth_bits: wp.array(dtype=wp.int32),
    pairs_per_camera: int,
    tiles_x: int,
    tiles_per_image: int,
    keys: wp.array(dtype=wp.int64),
    values: wp.array(dtype=wp.int32),
):
    """Key = image tile << 32 | depth bits (positive floats order as their int32 bits); value =
    pair id. Pair p's keys fill [tile_end[p] - tile_count[p], tile_end[p]) (an inclusive scan)."""
    pair = wp.tid()
    n = tile_count[pair]
    if n == 0:
        return
    c = pair // pairs_per_camera
    r = tile_rect[pair]
    slot = tile_end[pair] - wp.int64(n)
    dbits = wp.int64(depth_bits[pair])
    for ty in range(r[1], r[3]):
        for tx in range(r[0], r[2]):
            tile = wp.int64(c * tiles_per_image + ty * tiles_x + tx)
            keys[slot] = (tile << wp.int64(32)) | dbits
            values[slot] = pair
            slot += wp.int64(1)


@wp.kernel(enable_backward=False)
def tile_ranges_kernel(keys: wp.array(dtype=wp.int64), count: int, ranges: wp.array(dtype=wp.vec2i)):
    """ranges[tile] = [first, last + 1) of the tile's entries in the sorted key list."""
    i = wp.tid()
    tile = int(keys[i] >> wp.int64(32))
    if i == 0:
        ranges[tile] = wp.vec2i(i, ranges[tile][1])
    elif int(keys[i - 1] >> wp.int64(32)) != tile:
        ranges[tile] = wp.vec2i(i, ranges[tile][1])
    if i == count - 1:
        ranges[tile] = wp.vec2i(ranges[tile][0], i + 1)
    elif int(keys[i + 1] >> wp.int64(32)) != tile:
        ranges[tile] = wp.vec2i(ranges[tile][0], i + 1)


@wp.func
def tile_pixel(tile: int, t: int, tiles_x: int, tiles_per_image: int):
    """(camera, row, column) of thread t of an image tile: consecutive threads walk the
    tile's rows, so the 32 lanes of a warp share one tile (and its Gaussian list)."""
    c = tile // tiles_per_image
    r = tile - c * tiles_per_image
    ty = r // tiles_x
    tx = r - ty * tiles_x
    return wp.vec3i(c, ty * TILE_SIZE + t // TILE_SIZE, tx * TILE_SIZE + t - (t // TILE_SIZE) * TILE_SIZE)


@wp.func
def gaussian_alpha(m2: wp.vec2, cn: wp.vec3, o: float, px: float, py: float):
    """(alpha, dx, dy, G) at pixel centre (px, py); alpha is 0 where the Gaussian is skipped."""
    dx = px - m2[0]
    dy = py - m2[1]
    power = -0.5 * (cn[0] * dx * dx + cn[2] * dy * dy) - cn[1] * dx * dy
    alpha = float(0.0)
    G = float(0.0)
    if power <= 0.0:
        G = wp.exp(power)
        alpha = wp.min(ALPHA_MAX, o * G)
        if alpha < ALPHA_MIN:
            alpha = 0.0
    return wp.vec4(alpha, dx, dy, G)


@wp.func
def write_pixel(rgb: wp.array3d(dtype=wp.vec3), alpha: wp.array3d(dtype=float), depth_out: wp.array3d(dtype=float),
                final_t: wp.array3d(dtype=float), last: wp.array3d(dtype=wp.int32), c: int, v: int, u: int,
                colour: wp.vec3, T: float, dsum: float, end: int):
    """A composited pixel's outputs: colour, alpha 1 - T, expected depth (0 where alpha <=
    ``DEPTH_MIN_ALPHA``), the final transmittance and one past its last contributor."""
    rgb[c, v, u] = colour
    a_total = 1.0 - T
    alpha[c, v, u] = a_total
    z = float(0.0)
    if a_total > DEPTH_MIN_ALPHA:
        z = dsum / a_total
    depth_out[c, v, u] = z
    final_t[c, v, u] = T
    last[c, v, u] = end


TILE_PIXELS = wp.constant(TILE_SIZE * TILE_SIZE)  # a tile's pixels: the threads of its block
_batch_gaussian = wp.types.vector(length=6, dtype=float)  # mean x, y, conic a, b, c, opacity


@wp.kernel(enable_backward=False)
def rasterize_forward_kernel(
    ranges: wp.array(dtype=wp.vec2i),
    values: wp.array(dtype=wp.int32),
    mean2d: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    color: wp.array(dtype=wp.vec3),
    opacity: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    background: wp.vec3,
    tiles_x: int,
    tiles_per_image: int,
    labels: wp.array3d(dtype=wp.int32),
    pairs_per_camera: int,
    scene_start: wp.array(dtype=int),
    rgb: wp.array3d(dtype=wp.vec3),
    alpha: wp.array3d(dtype=float),
    depth_out: wp.array3d(dtype=float),
    final_t: wp.array3d(dtype=float),
    last: wp.array3d(dtype=wp.int32),
    gamma: wp.array3d(dtype=float),
):
    """One thread per pixel, launched as (image tile, pixel of the tile) with a block per
    tile: colour, alpha A = 1 - T, expected depth D / A (0 where A <= ``DEPTH_MIN_ALPHA``),
    the final transmittance T and one past the last contributor (kept for the backward).
    With ``labels`` (C, H, W) non-empty, also gamma[g, c, labels - 1] = max over the label's
    pixels of alpha T (label 0 = background).

    The block walks its tile's list in batches of one Gaussian per thread: each thread loads
    one into shared memory, then every pixel composites the batch from there (the loads of a
    batch overlap instead of each pixel waiting on each Gaussian in turn). The block stops
    once all its pixels are saturated. On CPU a block is one thread, so a batch one Gaussian.
    """
    tile, t = wp.tid()
    pix = tile_pixel(tile, t, tiles_x, tiles_per_image)
    c = pix[0]
    v = pix[1]
    u = pix[2]
    inside = v < rgb.shape[1] and u < rgb.shape[2]
    rng = ranges[tile]
    lanes = wp.block_dim()
    lane = t % lanes
    px = float(u) + 0.5
    py = float(v) + 0.5
    T = float(1.0)
    acc = wp.vec3(0.0)
    dsum = float(0.0)
    end = rng[0]
    label = int(0)
    if inside and labels.shape[0] > 0:
        label = labels[c, v, u]
    done = int(1)
    if inside:
        done = 0
    batch_pair = wp.tile_zeros(shape=TILE_PIXELS, dtype=int, storage="shared")
    batch = wp.tile_zeros(shape=TILE_PIXELS, dtype=_batch_gaussian, storage="shared")
    start = rng[0]
    while start < rng[1]:
        # A block-wide reduction: also the barrier before this batch overwrites the last one.
        if wp.tile_extract(wp.tile_sum(wp.tile(done)), 0) == lanes:
            break
        i = start + lane
        has = i < rng[1]
        pair = int(0)
        if has:
            pair = int(values[i])
        m2 = mean2d[pair]
        cn = conic[pair]
        wp.tile_scatter_masked(batch_pair, lane, pair, has)
        wp.tile_scatter_masked(batch, lane, _batch_gaussian(m2[0], m2[1], cn[0], cn[1], cn[2], opacity[pair]), has)
        count = wp.min(lanes, rng[1] - start)
        if done == 0:
            for b in range(count):
                gb = wp.tile_extract(batch, b)
                a = gaussian_alpha(wp.vec2(gb[0], gb[1]), wp.vec3(gb[2], gb[3], gb[4]), gb[5], px, py)[0]
                if a == 0.0:
                    continue
                next_t = T * (1.0 - a)
                if next_t < T_MIN:
                    done = 1
                    break
                g = wp.tile_extract(batch_pair, b)
                wgt = a * T
                acc = acc + wgt * color[g]
                dsum = dsum + wgt * depth[g]
                if label > 0:
                    first = int(0)
                    if scene_start.shape[0] > 0:
                        first = scene_start[c]
                    wp.atomic_max(gamma, first + (g - c * pairs_per_camera), c, label - 1, wgt)
                T = next_t
                end = start + b + 1
        start += lanes
    if inside:
        write_pixel(rgb, alpha, depth_out, final_t, last, c, v, u, acc + T * background, T, dsum, end)


@wp.kernel(enable_backward=False)
def rasterize_forward_cpu_kernel(
    ranges: wp.array(dtype=wp.vec2i),
    values: wp.array(dtype=wp.int32),
    mean2d: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    color: wp.array(dtype=wp.vec3),
    opacity: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    background: wp.vec3,
    tiles_x: int,
    tiles_per_image: int,
    labels: wp.array3d(dtype=wp.int32),
    pairs_per_camera: int,
    scene_start: wp.array(dtype=int),
    rgb: wp.array3d(dtype=wp.vec3),
    alpha: wp.array3d(dtype=float),
    depth_out: wp.array3d(dtype=float),
    final_t: wp.array3d(dtype=float),
    last: wp.array3d(dtype=wp.int32),
    gamma: wp.array3d(dtype=float),
):
    """``rasterize_forward_kernel``'s outputs, bit for bit, with each pixel walking its tile's list
    alone. A CPU block is one thread, so the block's shared-memory batches and reductions only add
    work there (1.46x the time of this loop on 4 x 320x240 views of 8k Gaussians)."""
    tile, t = wp.tid()
    pix = tile_pixel(tile, t, tiles_x, tiles_per_image)
    c = pix[0]
    v = pix[1]
    u = pix[2]
    if v >= rgb.shape[1] or u >= rgb.shape[2]:
        return
    rng = ranges[tile]
    px = float(u) + 0.5
    py = float(v) + 0.5
    T = float(1.0)
    acc = wp.vec3(0.0)
    dsum = float(0.0)
    end = rng[0]
    label = int(0)
    if labels.shape[0] > 0:
        label = labels[c, v, u]
    first = int(0)
    if scene_start.shape[0] > 0:
        first = scene_start[c]
    for i in range(rng[0], rng[1]):
        g = int(values[i])
        a = gaussian_alpha(mean2d[g], conic[g], opacity[g], px, py)[0]
        if a == 0.0:
            continue
        next_t = T * (1.0 - a)
        if next_t < T_MIN:
            break
        wgt = a * T
        acc = acc + wgt * color[g]
        dsum = dsum + wgt * depth[g]
        if label > 0:
            wp.atomic_max(gamma, first + (g - c * pairs_per_camera), c, label - 1, wgt)
        T = next_t
        end = i + 1
    write_pixel(rgb, alpha, depth_out, final_t, last, c, v, u, acc + T * background, T, dsum, end)


@wp.kernel(enable_backward=False)
def rasterize_backward_kernel(
    ranges: wp.array(dtype=wp.vec2i),
    values: wp.array(dtype=wp.int32),
    mean2d: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    color: wp.array(dtype=wp.vec3),
    opacity: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    background: wp.vec3,
    tiles_x: int,
    tiles_per_image: int,
    final_t: wp.array3d(dtype=float),
    depth_out: wp.array3d(dtype=float),
    last: wp.array3d(dtype=wp.int32),
    grad_rgb: wp.array4d(dtype=float),
    grad_alpha: wp.array3d(dtype=float),
    grad_depth_out: wp.array3d(dtype=float),
    grad_mean2d: wp.array(dtype=wp.vec2),
    grad_conic: wp.array(dtype=wp.vec3),
    grad_color: wp.array(dtype=wp.vec3),
    grad_opacity: wp.array(dtype=float),
    grad_depth: wp.array(dtype=float),
):
    """Adjoint of the compositing, back to front, launched as the forward is. The output
    gradients may have any strides (a sum's gradient is one broadcast value) or be null
    arrays (outputs the loss does not use).

    With w_j = alpha_j T_j, C = sum w_j c_j + T_N bg, D = sum w_j z_j, A = 1 - T_N:
    dC/dalpha_j = T_j c_j - (S_j + T_N bg) / (1 - alpha_j), S_j = sum_{k>j} w_k c_k,
    and likewise for D (without background); dA/dalpha_j = T_N / (1 - alpha_j). The expected
    depth D / A passes its gradient on to D (1 / A) and A (-depth / A).

    The block walks its tile's list from its furthest last contributor back to the front, in
    batches of one Gaussian per thread loaded into shared memory (as the forward does). The
    lanes of a warp walk each batch in lockstep (skipping what lies past the warp's furthest
    last contributor), sum each Gaussian's gradient over the warp and let one lane add it:
    ten atomics per Gaussian and warp instead of per pixel. So no lane may leave early;
    pixels outside the image contribute zeros.
    """
    tile, t = wp.tid()
    pix = tile_pixel(tile, t, tiles_x, tiles_per_image)
    c = pix[0]
    v = pix[1]
    u = pix[2]
    start = ranges[tile][0]
    lanes = wp.block_dim()
    lane = t % lanes
    px = float(u) + 0.5
    py = float(v) + 0.5
    t_final = float(1.0)
    g_rgb = wp.vec3(0.0)
    g_a = float(0.0)
    g_d = float(0.0)
    own_last = start
    if v < final_t.shape[1] and u < final_t.shape[2]:
        t_final = final_t[c, v, u]
        if grad_rgb.shape[0] > 0:
            g_rgb = wp.vec3(grad_rgb[c, v, u, 0], grad_rgb[c, v, u, 1], grad_rgb[c, v, u, 2])
        if grad_alpha.shape[0] > 0:
            g_a = grad_alpha[c, v, u]
        a_total = 1.0 - t_final
        if a_total > DEPTH_MIN_ALPHA and grad_depth_out.shape[0] > 0:
            g_z = grad_depth_out[c, v, u]
            g_d = g_z / a_total
            g_a = g_a - g_z * depth_out[c, v, u] / a_total
        own_last = int(last[c, v, u])
    T = t_final
    behind_rgb = wp.vec3(0.0)
    behind_d = float(0.0)
    bg_term = t_final * wp.dot(g_rgb, background)
    warp_last = warp_max(own_last)
    end = wp.tile_extract(wp.tile_max(wp.tile(own_last)), 0)
    batch_pair = wp.tile_zeros(shape=TILE_PIXELS, dtype=int, storage="shared")
    batch = wp.tile_zeros(shape=TILE_PIXELS, dtype=_batch_gaussian, storage="shared")
    batch_color_depth = wp.tile_zeros(shape=TILE_PIXELS, dtype=wp.vec4, storage="shared")
    while end > start:
        count = wp.min(lanes, end - start)
        # Thread `lane` loads the batch's lane-th Gaussian from the back.
        has = lane < count
        pair = int(0)
        if has:
            pair = int(values[end - 1 - lane])
        m2 = mean2d[pair]
        cn = conic[pair]
        col = color[pair]
        wp.tile_scatter_masked(batch_pair, lane, pair, has)
        wp.tile_scatter_masked(batch, lane, _batch_gaussian(m2[0], m2[1], cn[0], cn[1], cn[2], opacity[pair]), has)
        wp.tile_scatter_masked(batch_color_depth, lane, wp.vec4(col[0], col[1], col[2], depth[pair]), has)
        for b in range(count):
            i = end - 1 - b
            if i >= warp_last:
                continue  # the whole warp skips: none of its pixels reaches this far
            gb = wp.tile_extract(batch, b)
            cn_b = wp.vec3(gb[2], gb[3], gb[4])
            res = gaussian_alpha(wp.vec2(gb[0], gb[1]), cn_b, gb[5], px, py)
            a = res[0]
            if i >= own_last:
                a = 0.0
            d_color = wp.vec3(0.0)
            d_depth = float(0.0)
            d_opacity = float(0.0)
            d_mean2d = wp.vec2(0.0)
            d_conic = wp.vec3(0.0)
            hit = int(0)
            if a > 0.0:
                hit = 1
                one_minus = 1.0 - a
                T = T / one_minus
                wgt = a * T
                cd = wp.tile_extract(batch_color_depth, b)
                col_b = wp.vec3(cd[0], cd[1], cd[2])
                z = cd[3]
                d_color = wgt * g_rgb
                d_depth = wgt * g_d
                g_alpha = (T * wp.dot(col_b, g_rgb) - (wp.dot(behind_rgb, g_rgb) + bg_term) / one_minus
                           + g_d * (T * z - behind_d / one_minus) + g_a * t_final / one_minus)
                behind_rgb = behind_rgb + wgt * col_b
                behind_d = behind_d + wgt * z
                # alpha = o G below the 0.99 clamp; at the clamp it is constant.
                if gb[5] * res[3] < ALPHA_MAX:
                    G = res[3]
                    dx = res[1]
                    dy = res[2]
                    d_opacity = g_alpha * G
                    g_power = g_alpha * a
                    d_mean2d = g_power * wp.vec2(cn_b[0] * dx + cn_b[1] * dy, cn_b[1] * dx + cn_b[2] * dy)
                    d_conic = g_power * wp.vec3(-0.5 * dx * dx, -dx * dy, -0.5 * dy * dy)
            if warp_any(hit) != 0:
                d_color = wp.vec3(warp_sum(d_color[0]), warp_sum(d_color[1]), warp_sum(d_color[2]))
                d_depth = warp_sum(d_depth)
                d_opacity = warp_sum(d_opacity)
                d_mean2d = wp.vec2(warp_sum(d_mean2d[0]), warp_sum(d_mean2d[1]))
                d_conic = wp.vec3(warp_sum(d_conic[0]), warp_sum(d_conic[1]), warp_sum(d_conic[2]))
                if warp_leader() != 0:
                    g = wp.tile_extract(batch_pair, b)
                    wp.atomic_add(grad_color, g, d_color)
                    wp.atomic_add(grad_depth, g, d_depth)
                    wp.atomic_add(grad_opacity, g, d_opacity)
                    wp.atomic_add(grad_mean2d, g, d_mean2d)
                    wp.atomic_add(grad_conic, g, d_conic)
        end -= count
        # A block-wide reduction as the barrier before the next batch overwrites this one.
        wp.tile_sum(wp.tile(count))
