"""Warp kernels of the N-channel Gaussian rasterizer, forward and hand-written backward.

One code path for device "cpu" and "cuda". Semantics are those of the original
3DGS rasterizer, with gsplat's pixel convention:

* EWA projection, 2D mean ``(fx·x/z + cx, fy·y/z + cy)``, 0.3 px² low-pass on the
  2D covariance diagonal, culling outside ``(near, far)``, radius
  ``ceil(3·sqrt(λ_max))``; a Gaussian reaches every pixel of the 16x16 tiles its
  radius square touches.
* Pairs sorted by (block, depth) with Warp radix sorts, where 8x8 blocks refine
  the 16x16 tiles without changing which Gaussian reaches which pixel (see
  ``BLOCK_SIZE``); this keeps each pixel's list short on a single CPU thread.
* Front-to-back compositing at pixel centres ``(u+0.5, v+0.5)``:
  ``α = min(0.99, o·exp(-power))``, skip ``α < 1/255``, and stop before the
  Gaussian that would take transmittance below 1e-4.
* Per pixel, the id of the *median* Gaussian, the one that takes transmittance
  below 0.5 (2DGS/RaDe-GS median depth; −1 where T stays ≥ 0.5): one int
  write per pixel, no gradient.
* Backward kernels walk back to front and recover transmittance by division, as in 3DGS.

Any number of channels C is blended in the same pass, which is how RGB,
normals, distances and 32-d affinity features share one rasterizer; the
kernels walk the channels four at a time (``vec4``, zero-padded). The backward
needs one scalar per pixel for all channels: with g = ∂L/∂pixel,
∂L/∂α_i = T_i (q_i·g) − (Σ_{j>i} w_j q_j·g + T_final bg·g) / (1 − α_i).
The dense float64 twin lives in :mod:`.reference`; tests hold the two together.

Every kernel's index is ``wp.tid() + offset``, so that on the CPU one launch can run as
several over disjoint pieces of its range, one thread each (``WarpLauncher.split``);
each piece writes only its own indices, except the backward's per-Gaussian sums, which
go to per-thread buffers (``sum_gradient_parts_kernel`` adds them up).
"""
from __future__ import annotations

import warp as wp

from .. import sh as _sh
from .constants import ALPHA_MAX, ALPHA_MIN, LOW_PASS, T_MIN, TILE_SIZE

# Pairs are binned into 8x8 blocks, each a quarter of a 16x16 tile: a Gaussian enters a
# block only if its tile rectangle (the 3DGS rule) holds the block *and* its α ≥ 1/255
# ellipse reaches a pixel centre there. Pixels it leaves out would skip it anyway
# (α < 1/255), so the output is that of 16x16 tiles, with far fewer pairs per pixel.
BLOCK_SIZE = 8
BLOCKS_PER_TILE = TILE_SIZE // BLOCK_SIZE

wp.set_module_options({"enable_backward": False})  # gradients are hand-written below

vec8 = wp.types.vector(length=8, dtype=wp.float32)  # splat: mx, my, conic a, b, c, opacity, z, max power
mat23 = wp.types.matrix(shape=(2, 3), dtype=wp.float32)


@wp.struct
class ViewParams:
    """Camera constants of one call: world-to-camera rotation/translation, pinhole, tile grid."""

    rot: wp.mat33
    trans: wp.vec3
    fx: float
    fy: float
    cx: float
    cy: float
    lim_x_neg: float  # clamp of x/z used by the EWA Jacobian (1.3 × half-FOV for a centred camera)
    lim_x_pos: float
    lim_y_neg: float
    lim_y_pos: float
    near: float
    far: float
    tiles_x: int
    tiles_y: int
    blocks_x: int
    blocks_y: int


@wp.func
def quat_to_rotmat(q: wp.vec4) -> wp.mat33:
    """Rotation of a unit quaternion stored w, x, y, z."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return wp.mat33(
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )


@wp.func
def quat_to_rotmat_vjp(q: wp.vec4, g: wp.mat33) -> wp.vec4:
    """∂L/∂q of :func:`quat_to_rotmat` given ∂L/∂R (q unit, w x y z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return 2.0 * wp.vec4(
        -z * g[0, 1] + y * g[0, 2] + z * g[1, 0] - x * g[1, 2] - y * g[2, 0] + x * g[2, 1],
        y * g[0, 1] + z * g[0, 2] + y * g[1, 0] - 2.0 * x * g[1, 1] - w * g[1, 2] + z * g[2, 0] + w * g[2, 1]
        - 2.0 * x * g[2, 2],
        -2.0 * y * g[0, 0] + x * g[0, 1] + w * g[0, 2] + x * g[1, 0] + z * g[1, 2] - w * g[2, 0] + z * g[2, 1]
        - 2.0 * y * g[2, 2],
        -2.0 * z * g[0, 0] - w * g[0, 1] + x * g[0, 2] + w * g[1, 0] - 2.0 * z * g[1, 1] + y * g[1, 2] + x * g[2, 0]
        + y * g[2, 1],
    )


@wp.func
def ewa_jacobian(p: wp.vec3, view: ViewParams) -> mat23:
    """∂(pixel)/∂(camera point), with x/z and y/z clamped to the widened frustum (3DGS)."""
    z = p[2]
    tx = z * wp.clamp(p[0] / z, -view.lim_x_neg, view.lim_x_pos)
    ty = z * wp.clamp(p[1] / z, -view.lim_y_neg, view.lim_y_pos)
    return mat23(view.fx / z, 0.0, -view.fx * tx / (z * z), 0.0, view.fy / z, -view.fy * ty / (z * z))


@wp.func
def world_cov(q: wp.vec4, s: wp.vec3) -> wp.mat33:
    m = quat_to_rotmat(wp.normalize(q)) * wp.diag(s)
    return m * wp.transpose(m)


@wp.kernel
def project_kernel(
    offset: int,
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
    view: ViewParams,
    means2d: wp.array(dtype=wp.vec2),
    splats: wp.array(dtype=vec8),
    depth_keys: wp.array(dtype=float),  # [2N] radix-sort buffer: depths, then scratch
    order: wp.array(dtype=wp.int32),  # [2N] radix-sort buffer: Gaussian ids, then scratch
    radii: wp.array(dtype=wp.int32),
    rects: wp.array(dtype=wp.vec4i),
    counts: wp.array(dtype=wp.int32),
):
    i = wp.tid() + offset
    p = view.rot * means[i] + view.trans
    z = p[2]
    depth_keys[i] = z
    order[i] = i
    radii[i] = 0
    counts[i] = 0
    means2d[i] = wp.vec2(0.0)
    if z <= view.near or z >= view.far:
        return
    jac = ewa_jacobian(p, view)
    cov2 = jac * (view.rot * world_cov(quats[i], scales[i]) * wp.transpose(view.rot)) * wp.transpose(jac)
    a = cov2[0, 0] + LOW_PASS
    b = cov2[0, 1]
    c = cov2[1, 1] + LOW_PASS
    det = a * c - b * b
    if det <= 0.0:
        return
    mx = view.fx * p[0] / z + view.cx
    my = view.fy * p[1] / z + view.cy
    means2d[i] = wp.vec2(mx, my)
    mid = 0.5 * (a + c)
    r = wp.ceil(3.0 * wp.sqrt(mid + wp.sqrt(wp.max(0.1, mid * mid - det))))
    tx, ty = float(view.tiles_x), float(view.tiles_y)
    x0 = int(wp.min(wp.max(wp.floor((mx - r) / float(TILE_SIZE)), 0.0), tx))
    x1 = int(wp.min(wp.max(wp.ceil((mx + r) / float(TILE_SIZE)), 0.0), tx))
    y0 = int(wp.min(wp.max(wp.floor((my - r) / float(TILE_SIZE)), 0.0), ty))
    y1 = int(wp.min(wp.max(wp.ceil((my + r) / float(TILE_SIZE)), 0.0), ty))
    if x1 <= x0 or y1 <= y0:
        return
    o = opacities[i]
    # power above log(255·o) means α < 1/255: lets the pixel loop skip exp() for most pairs
    max_power = wp.log(255.0 * o)
    splats[i] = vec8(mx, my, c / det, -b / det, a / det, o, z, max_power)
    radii[i] = int(r)
    if max_power < 0.0:
        return
    # bounding box of the α ≥ 1/255 ellipse dᵀΣ⁻¹d ≤ 2·max_power, padded against rounding
    ex = wp.sqrt(2.0 * max_power * a) + 0.01
    ey = wp.sqrt(2.0 * max_power * c) + 0.01
    bpt = float(BLOCKS_PER_TILE)
    bx0 = int(wp.max(wp.floor(wp.ceil(mx - ex - 0.5) / float(BLOCK_SIZE)), float(x0) * bpt))
    bx1 = int(wp.min(wp.floor(wp.floor(mx + ex - 0.5) / float(BLOCK_SIZE)) + 1.0,
                     wp.min(float(x1) * bpt, float(view.blocks_x))))
    by0 = int(wp.max(wp.floor(wp.ceil(my - ey - 0.5) / float(BLOCK_SIZE)), float(y0) * bpt))
    by1 = int(wp.min(wp.floor(wp.floor(my + ey - 0.5) / float(BLOCK_SIZE)) + 1.0,
                     wp.min(float(y1) * bpt, float(view.blocks_y))))
    if bx1 <= bx0 or by1 <= by0:
        return
    rects[i] = wp.vec4i(bx0, by0, bx1, by1)
    counts[i] = (bx1 - bx0) * (by1 - by0)


@wp.kernel
def copy_channels_kernel(offset: int, src: wp.array2d(dtype=float), dst: wp.array2d(dtype=float)):
    """dst[i, c] = src[i, c], zero where dst is wider: pads to and from groups of four."""
    i = wp.tid() + offset
    n = wp.min(src.shape[1], dst.shape[1])
    for c in range(n):
        dst[i, c] = src[i, c]
    for c in range(n, dst.shape[1]):
        dst[i, c] = 0.0


@wp.kernel
def gather_counts_kernel(
    offset: int, order: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)
):
    j = wp.tid() + offset
    out[j] = counts[order[j]]


@wp.kernel
def emit_kernel(
    offset: int,
    order: wp.array(dtype=wp.int32),  # Gaussians front to back
    counts: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),  # inclusive cumulative sum of counts[order]
    rects: wp.array(dtype=wp.vec4i),
    blocks_x: int,
    keys: wp.array(dtype=wp.int32),
    ids: wp.array(dtype=wp.int32),
):
    j = wp.tid() + offset
    i = order[j]
    n = counts[i]
    if n == 0:
        return
    k = offsets[j] - n
    r = rects[i]
    for by in range(r[1], r[3]):
        for bx in range(r[0], r[2]):
            keys[k] = by * blocks_x + bx
            ids[k] = i
            k += 1


@wp.kernel
def block_ranges_kernel(
    offset: int, keys: wp.array(dtype=wp.int32), count: int, ranges: wp.array2d(dtype=wp.int32)
):
    i = wp.tid() + offset
    block = keys[i]
    if i == 0:
        ranges[block, 0] = i
    elif keys[i - 1] != block:
        ranges[block, 0] = i
    if i == count - 1:
        ranges[block, 1] = i + 1
    elif keys[i + 1] != block:
        ranges[block, 1] = i + 1


@wp.func
def splat_power(s: vec8, px: float, py: float) -> float:
    dx = s[0] - px
    dy = s[1] - py
    return 0.5 * (s[2] * dx * dx + s[4] * dy * dy) + s[3] * dx * dy


@wp.kernel
def raster_forward_kernel(
    offset: int,
    ranges: wp.array2d(dtype=wp.int32),
    ids: wp.array(dtype=wp.int32),
    splats: wp.array(dtype=vec8),
    colors: wp.array2d(dtype=wp.vec4),  # [N, C4]: channels in groups of four (zero-padded)
    background: wp.array(dtype=wp.vec4),  # [C4]
    width: int,
    blocks_x: int,
    image4: wp.array2d(dtype=wp.vec4),  # [H*W, C4] scratch accumulator
    image: wp.array2d(dtype=float),  # [H*W, C]
    alpha: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    final_t: wp.array(dtype=float),
    last_ids: wp.array(dtype=wp.int32),
    n_touched: wp.array(dtype=wp.int32),
    median_ids: wp.array(dtype=wp.int32),
):
    pix = wp.tid() + offset
    v = pix // width
    u = pix - v * width
    block = (v // BLOCK_SIZE) * blocks_x + u // BLOCK_SIZE
    start = ranges[block, 0]
    end = ranges[block, 1]
    px = float(u) + 0.5
    py = float(v) + 0.5
    nc = colors.shape[1]
    for c in range(nc):
        image4[pix, c] = wp.vec4(0.0)
    t = float(1.0)
    d = float(0.0)
    last = start - 1
    n = int(0)
    median = int(-1)
    for i in range(start, end):
        g = ids[i]
        s = splats[g]
        power = splat_power(s, px, py)
        if power < 0.0 or power > s[7]:
            continue
        a = wp.min(ALPHA_MAX, s[5] * wp.exp(-power))
        if a < ALPHA_MIN:
            continue
        t_next = t * (1.0 - a)
        if t_next < T_MIN:
            break
        w = a * t
        for c in range(nc):
            image4[pix, c] += w * colors[g, c]
        d += w * s[6]
        if t >= 0.5 and t_next < 0.5:
            median = g
        t = t_next
        last = i
        n += 1
    for c in range(nc):
        image4[pix, c] += t * background[c]
    for c in range(image.shape[1]):
        image[pix, c] = image4[pix, c // 4][c % 4]
    alpha[pix] = 1.0 - t
    depth[pix] = d
    final_t[pix] = t
    last_ids[pix] = last
    n_touched[pix] = n
    median_ids[pix] = median


@wp.kernel
def raster_backward_kernel(
    offset: int,
    ranges: wp.array2d(dtype=wp.int32),
    ids: wp.array(dtype=wp.int32),
    splats: wp.array(dtype=vec8),
    colors: wp.array2d(dtype=wp.vec4),
    background: wp.array(dtype=wp.vec4),
    width: int,
    blocks_x: int,
    final_t: wp.array(dtype=float),
    last_ids: wp.array(dtype=wp.int32),
    grad_image: wp.array2d(dtype=float),  # [H*W, C], any strides
    grad4: wp.array2d(dtype=wp.vec4),  # [H*W, C4] scratch: grad_image in groups of four
    grad_alpha: wp.array(dtype=float),
    grad_depth: wp.array(dtype=float),
    grad_means2d: wp.array(dtype=wp.vec2),
    grad_conics: wp.array(dtype=wp.vec3),
    grad_opacities: wp.array(dtype=float),
    grad_colors: wp.array2d(dtype=wp.vec4),
    grad_z: wp.array(dtype=float),
):
    pix = wp.tid() + offset
    v = pix // width
    u = pix - v * width
    block = (v // BLOCK_SIZE) * blocks_x + u // BLOCK_SIZE
    start = ranges[block, 0]
    last = last_ids[pix]
    px = float(u) + 0.5
    py = float(v) + 0.5
    nc = colors.shape[1]
    g_alpha = grad_alpha[pix]
    g_depth = grad_depth[pix]
    t = final_t[pix]
    # behind = Σ_{j>i} w_j (q_j·g) + T_final (bg·g), one scalar for all channels: then
    # ∂L/∂α_i = T_i (q_i·g) − behind / (1 − α_i), with q = (colour, 1, z) and g = ∂L/∂(image, alpha, depth)
    behind = float(0.0)
    nch = grad_image.shape[1]
    for c in range(nc):
        q = wp.vec4(0.0)
        for j in range(4):
            if 4 * c + j < nch:
                q[j] = grad_image[pix, 4 * c + j]
        grad4[pix, c] = q
        behind += wp.dot(background[c], q)
    behind *= t
    for k in range(last - start + 1):
        i = last - k
        g = ids[i]
        s = splats[g]
        power = splat_power(s, px, py)
        if power < 0.0 or power > s[7]:
            continue
        gauss = wp.exp(-power)
        raw = s[5] * gauss
        a = wp.min(ALPHA_MAX, raw)
        if a < ALPHA_MIN:
            continue
        one_minus = 1.0 - a
        t = t / one_minus  # transmittance in front of Gaussian i
        w = a * t
        z = s[6]
        q_dot_g = g_alpha + z * g_depth
        for c in range(nc):
            gc = grad4[pix, c]
            q_dot_g += wp.dot(colors[g, c], gc)
            wp.atomic_add(grad_colors, g, c, w * gc)
        wp.atomic_add(grad_z, g, w * g_depth)
        g_a = t * q_dot_g - behind / one_minus
        behind += w * q_dot_g
        if raw < ALPHA_MAX:  # the 0.99 clamp has zero gradient
            wp.atomic_add(grad_opacities, g, gauss * g_a)
            g_p = -a * g_a  # ∂L/∂power
            dx = s[0] - px
            dy = s[1] - py
            wp.atomic_add(grad_conics, g, wp.vec3(0.5 * dx * dx * g_p, dx * dy * g_p, 0.5 * dy * dy * g_p))
            wp.atomic_add(grad_means2d, g, wp.vec2((s[2] * dx + s[3] * dy) * g_p, (s[3] * dx + s[4] * dy) * g_p))


@wp.kernel
def sum_gradient_parts_kernel(
    offset: int,
    grad_means2d: wp.array2d(dtype=wp.vec2),  # [parts, N]
    grad_conics: wp.array2d(dtype=wp.vec3),
    grad_opacities: wp.array2d(dtype=float),
    grad_colors: wp.array3d(dtype=wp.vec4),  # [parts, N, C4]
    grad_z: wp.array2d(dtype=float),
):
    """Part 0 becomes the sum over parts, added in part order: the per-thread sums of a split
    ``raster_backward_kernel``, combined the same way every run."""
    i = wp.tid() + offset
    for p in range(1, grad_means2d.shape[0]):
        grad_means2d[0, i] = grad_means2d[0, i] + grad_means2d[p, i]
        grad_conics[0, i] = grad_conics[0, i] + grad_conics[p, i]
        grad_opacities[0, i] = grad_opacities[0, i] + grad_opacities[p, i]
        for c in range(grad_colors.shape[2]):
            grad_colors[0, i, c] = grad_colors[0, i, c] + grad_colors[p, i, c]
        grad_z[0, i] = grad_z[0, i] + grad_z[p, i]


@wp.kernel
def project_backward_kernel(
    offset: int,
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    view: ViewParams,
    radii: wp.array(dtype=wp.int32),
    splats: wp.array(dtype=vec8),
    grad_means2d: wp.array(dtype=wp.vec2),
    grad_conics: wp.array(dtype=wp.vec3),
    grad_z: wp.array(dtype=float),
    grad_means: wp.array(dtype=wp.vec3),
    grad_quats: wp.array(dtype=wp.vec4),
    grad_scales: wp.array(dtype=wp.vec3),
):
    i = wp.tid() + offset
    if radii[i] == 0:
        grad_means[i] = wp.vec3(0.0)
        grad_quats[i] = wp.vec4(0.0)
        grad_scales[i] = wp.vec3(0.0)
        return
    p = view.rot * means[i] + view.trans
    x, y, z = p[0], p[1], p[2]
    q = quats[i]
    qn = wp.normalize(q)
    rot = quat_to_rotmat(qn)
    s = scales[i]
    m = rot * wp.diag(s)
    cov3 = view.rot * (m * wp.transpose(m)) * wp.transpose(view.rot)
    jac = ewa_jacobian(p, view)
    sp = splats[i]
    conic = wp.mat22(sp[2], sp[3], sp[3], sp[4])
    gc = grad_conics[i]
    # conic = Σ2d⁻¹ ⇒ ∂L/∂Σ2d = −Q Gq Q (symmetric Gq: the off-diagonal entry appears twice)
    g_cov2 = -(conic * wp.mat22(gc[0], 0.5 * gc[1], 0.5 * gc[1], gc[2]) * conic)
    g_cov3 = wp.transpose(jac) * g_cov2 * jac
    g_jac = 2.0 * (g_cov2 * jac * cov3)
    g_sigma = wp.transpose(view.rot) * g_cov3 * view.rot
    g_m = 2.0 * (g_sigma * m)
    g_rot = g_m * wp.diag(s)
    g_s = wp.vec3(0.0)
    for a in range(3):
        for b in range(3):
            g_s[b] += rot[a, b] * g_m[a, b]
    g_qn = quat_to_rotmat_vjp(qn, g_rot)
    g_q = (g_qn - qn * wp.dot(qn, g_qn)) / wp.length(q)
    # camera-space point: 2D mean, depth, and the Jacobian's own dependence on p
    fx, fy = view.fx, view.fy
    gm = grad_means2d[i]
    iz = 1.0 / z
    iz2 = iz * iz
    g_px = fx * iz * gm[0]
    g_py = fy * iz * gm[1]
    g_pz = -fx * x * iz2 * gm[0] - fy * y * iz2 * gm[1] + grad_z[i]
    g_pz += -fx * iz2 * g_jac[0, 0] - fy * iz2 * g_jac[1, 1]
    ux = x * iz
    if ux >= -view.lim_x_neg and ux <= view.lim_x_pos:
        g_px += -fx * iz2 * g_jac[0, 2]
        g_pz += 2.0 * fx * x * iz2 * iz * g_jac[0, 2]
    else:
        g_pz += fx * wp.clamp(ux, -view.lim_x_neg, view.lim_x_pos) * iz2 * g_jac[0, 2]
    uy = y * iz
    if uy >= -view.lim_y_neg and uy <= view.lim_y_pos:
        g_py += -fy * iz2 * g_jac[1, 2]
        g_pz += 2.0 * fy * y * iz2 * iz * g_jac[1, 2]
    else:
        g_pz += fy * wp.clamp(uy, -view.lim_y_neg, view.lim_y_pos) * iz2 * g_jac[1, 2]
    grad_means[i] = wp.transpose(view.rot) * wp.vec3(g_px, g_py, g_pz)
    grad_quats[i] = g_q
    grad_scales[i] = g_s


# --------------------------------------------------------------------------- view-dependent colour
# 3DGS's SH colour of each Gaussian for one camera, the degree-3 basis of :mod:`decoupled_gaussian.sh` (its torch
# ``sh_to_rgb`` is the reference the tests hold these to). A Gaussian's colour and gradients are its own, so the
# launches split over threads with no shared sums.
vec15 = wp.types.vector(length=15, dtype=wp.float32)
SH_C0 = wp.constant(_sh.C0)
SH_C1 = wp.constant(_sh.C1)
SH_C2_0, SH_C2_1, SH_C2_2, SH_C2_3, SH_C2_4 = (wp.constant(c) for c in _sh.C2)
SH_C3_0, SH_C3_1, SH_C3_2, SH_C3_3, SH_C3_4, SH_C3_5, SH_C3_6 = (wp.constant(c) for c in _sh.C3)


@wp.func
def sh_rest_basis(d: wp.vec3) -> vec15:
    """The 15 basis values after the DC term at unit direction ``d`` (degrees 1–3, 3DGS order and signs)."""
    x, y, z = d[0], d[1], d[2]
    xx, yy, zz = x * x, y * y, z * z
    return vec15(
        -SH_C1 * y, SH_C1 * z, -SH_C1 * x,
        SH_C2_0 * x * y, SH_C2_1 * y * z, SH_C2_2 * (2.0 * zz - xx - yy), SH_C2_3 * x * z, SH_C2_4 * (xx - yy),
        SH_C3_0 * y * (3.0 * xx - yy), SH_C3_1 * x * y * z, SH_C3_2 * y * (4.0 * zz - xx - yy),
        SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy), SH_C3_4 * x * (4.0 * zz - xx - yy), SH_C3_5 * z * (xx - yy),
        SH_C3_6 * x * (xx - 3.0 * yy),
    )


@wp.func
def sh_rest_basis_vjp(d: wp.vec3, s: vec15) -> wp.vec3:
    """Σ_k s_k ∇B_k(d): the gradient, with respect to the direction, of the rest basis weighted by ``s``."""
    x, y, z = d[0], d[1], d[2]
    xx, yy, zz = x * x, y * y, z * z
    g = wp.vec3(-SH_C1 * s[2], -SH_C1 * s[0], SH_C1 * s[1])
    g += wp.vec3(SH_C2_0 * y, SH_C2_0 * x, 0.0) * s[3]
    g += wp.vec3(0.0, SH_C2_1 * z, SH_C2_1 * y) * s[4]
    g += wp.vec3(-2.0 * SH_C2_2 * x, -2.0 * SH_C2_2 * y, 4.0 * SH_C2_2 * z) * s[5]
    g += wp.vec3(SH_C2_3 * z, 0.0, SH_C2_3 * x) * s[6]
    g += wp.vec3(2.0 * SH_C2_4 * x, -2.0 * SH_C2_4 * y, 0.0) * s[7]
    g += wp.vec3(6.0 * x * y, 3.0 * (xx - yy), 0.0) * (SH_C3_0 * s[8])
    g += wp.vec3(y * z, x * z, x * y) * (SH_C3_1 * s[9])
    g += wp.vec3(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z) * (SH_C3_2 * s[10])
    g += wp.vec3(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy) * (SH_C3_3 * s[11])
    g += wp.vec3(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z) * (SH_C3_4 * s[12])
    g += wp.vec3(2.0 * x * z, -2.0 * y * z, xx - yy) * (SH_C3_5 * s[13])
    g += wp.vec3(3.0 * (xx - yy), -6.0 * x * y, 0.0) * (SH_C3_6 * s[14])
    return g


@wp.func
def sh_raw_color(dc: wp.vec3, rest: wp.array2d(dtype=wp.vec3), i: int, count: int, basis: vec15) -> wp.vec3:
    """Σ_k B_k c_k + 0.5 over the DC term and the first ``count`` rest coefficients."""
    c = SH_C0 * dc
    for k in range(count):
        c += basis[k] * rest[i, k]
    return c + wp.vec3(0.5)


@wp.kernel
def sh_color_kernel(
    offset: int,
    means: wp.array(dtype=wp.vec3),
    sh_dc: wp.array2d(dtype=wp.vec3),  # [N, 1]
    sh_rest: wp.array2d(dtype=wp.vec3),  # [N, K - 1] (or a [1, 1] stand-in when count is 0)
    count: int,  # rest coefficients of the active degree: 0, 3, 8 or 15
    center: wp.vec3,
    colors: wp.array(dtype=wp.vec3),
):
    """RGB ``max(Σ B_k c_k + 0.5, 0)`` along the unit direction from the camera centre to the mean (3DGS)."""
    i = wp.tid() + offset
    v = means[i] - center
    d = v / wp.max(wp.length(v), 1.0e-12)
    c = sh_raw_color(sh_dc[i, 0], sh_rest, i, count, sh_rest_basis(d))
    colors[i] = wp.vec3(wp.max(c[0], 0.0), wp.max(c[1], 0.0), wp.max(c[2], 0.0))


@wp.kernel
def sh_color_backward_kernel(
    offset: int,
    means: wp.array(dtype=wp.vec3),
    sh_dc: wp.array2d(dtype=wp.vec3),
    sh_rest: wp.array2d(dtype=wp.vec3),
    count: int,
    center: wp.vec3,
    grad_colors: wp.array(dtype=wp.vec3),
    grad_means: wp.array(dtype=wp.vec3),
    grad_dc: wp.array2d(dtype=wp.vec3),
    grad_rest: wp.array2d(dtype=wp.vec3),  # [N, K - 1]: only the first ``count`` columns are written
):
    i = wp.tid() + offset
    v = means[i] - center
    r = wp.max(wp.length(v), 1.0e-12)
    d = v / r
    basis = sh_rest_basis(d)
    c = sh_raw_color(sh_dc[i, 0], sh_rest, i, count, basis)
    g_in = grad_colors[i]
    # clamp_min's gradient passes where the raw colour is at or above 0
    g = wp.vec3(wp.where(c[0] >= 0.0, g_in[0], 0.0), wp.where(c[1] >= 0.0, g_in[1], 0.0),
                wp.where(c[2] >= 0.0, g_in[2], 0.0))
    grad_dc[i, 0] = SH_C0 * g
    s = vec15(0.0)
    for k in range(count):
        grad_rest[i, k] = basis[k] * g
        s[k] = wp.dot(sh_rest[i, k], g)
    g_dir = sh_rest_basis_vjp(d, s)
    grad_means[i] = (g_dir - d * wp.dot(d, g_dir)) / r
