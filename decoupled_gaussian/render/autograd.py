"""The rasterizer as one ``torch.autograd.Function`` over the Warp kernels of :mod:`.kernels`.

torch only allocates here: fills, gathers and scans are Warp's, which keeps the glue free of
torch's thread-pool wake-ups on a busy CPU. Every per-Gaussian and per-pixel kernel runs through
``WarpLauncher.split``, over all cores on the CPU; the backward gives each thread its own gradient
buffers and sums them in thread order, so its gradients are the same run to run.
"""
from __future__ import annotations

import torch
import warp as wp

from ..warp_interop import WarpLauncher, to_warp
from .kernels import (
    ViewParams,
    block_ranges_kernel,
    copy_channels_kernel,
    emit_kernel,
    gather_counts_kernel,
    project_backward_kernel,
    project_kernel,
    raster_backward_kernel,
    raster_forward_kernel,
    sh_color_backward_kernel,
    sh_color_kernel,
    sum_gradient_parts_kernel,
    vec8,
)

# Pieces of the image per thread in a split pixel launch: its rows differ in cost (empty sky, a dense
# object), and eight interleaved bands of rows per thread share that out evenly.
PIXEL_PIECES = 8
# Each part of a split backward adds into its own [N, 7 + C4] float32 sums (1M Gaussians with 36 channels:
# 172 MB a part); the parts beyond the first get at most this many bytes, so many cores do not multiply that.
GRADIENT_PARTS_BYTES = 1 << 30


def _to_warp4(t: torch.Tensor) -> wp.array:
    """[rows, 4·G] float32 (contiguous) as a Warp [rows, G] array of vec4."""
    return to_warp(t.view(t.shape[0], t.shape[1] // 4, 4), wp.vec4)


def _gradient_arrays(g_means2d, g_conics, g_opacities, g_colors4, g_z) -> list:
    """The raster backward's per-Gaussian sums as Warp arrays: one thread's ``[N, …]`` or all threads'
    ``[parts, N, …]``."""
    return [to_warp(g_means2d, wp.vec2), to_warp(g_conics, wp.vec3), to_warp(g_opacities),
            to_warp(g_colors4.unflatten(-1, (-1, 4)), wp.vec4), to_warp(g_z)]


def _grouped(launch: WarpLauncher, t: torch.Tensor, groups: int) -> torch.Tensor:
    """[rows, C] → [rows, 4·groups], zero-padded, so channel loops run four at a time."""
    if t.shape[1] == 4 * groups and t.is_contiguous():
        return t
    out = torch.empty(t.shape[0], 4 * groups, dtype=torch.float32, device=t.device)
    if out.numel():
        launch.split(copy_channels_kernel, out.shape[0], [to_warp(t), to_warp(out)])
    return out


def _ungrouped(launch: WarpLauncher, t: torch.Tensor, channels: int) -> torch.Tensor:
    """Inverse of :func:`_grouped`: the first ``channels`` columns, contiguous."""
    if t.shape[1] == channels:
        return t
    out = torch.empty(t.shape[0], channels, dtype=torch.float32, device=t.device)
    if out.numel():
        launch.split(copy_channels_kernel, out.shape[0], [to_warp(t), to_warp(out)])
    return out


def _cotangent(grad: torch.Tensor | None, shape: tuple, like: torch.Tensor) -> torch.Tensor:
    """An output's gradient as a (possibly strided, never copied when avoidable) view."""
    if grad is None:
        return torch.zeros((), dtype=torch.float32, device=like.device).expand(shape)
    return grad.float().reshape(shape)


def _project(launch: WarpLauncher, means, quats, scales, opacities, means2d, view: ViewParams):
    """Splats, radii and block rectangles of every Gaussian, and its ids radix-sorted front to back."""
    n = means.shape[0]
    f32, i32 = dict(dtype=torch.float32, device=means.device), dict(dtype=torch.int32, device=means.device)
    splats = torch.empty(n, 8, **f32)
    depth_keys = torch.empty(2 * n, **f32)
    order = torch.empty(2 * n, **i32)
    radii = torch.empty(n, **i32)
    rects = torch.empty(n, 4, **i32)
    counts = torch.empty(n, **i32)
    launch.split(project_kernel, n, [
        to_warp(means, wp.vec3), to_warp(quats, wp.vec4), to_warp(scales, wp.vec3), to_warp(opacities), view,
        to_warp(means2d, wp.vec2), to_warp(splats, vec8), to_warp(depth_keys), to_warp(order), to_warp(radii),
        to_warp(rects, wp.vec4i), to_warp(counts)])
    wp.utils.radix_sort_pairs(to_warp(depth_keys), to_warp(order), n)  # Warp's sorts take 2x buffers
    return splats, radii, rects, counts, order[:n]


def _bin(launch: WarpLauncher, order, counts, rects, view: ViewParams):
    """Pairs sorted by (block, depth), as ``ranges [blocks, 2]`` into ``ids``: each Gaussian emits its
    blocks in depth order, then a stable radix sort on the block id alone keeps that order per block."""
    n = order.shape[0]
    i32 = dict(dtype=torch.int32, device=order.device)
    sorted_counts = torch.empty(n, **i32)
    offsets = torch.empty(n, **i32)
    launch.split(gather_counts_kernel, n, [to_warp(order), to_warp(counts), to_warp(sorted_counts)])
    if n:
        wp.utils.array_scan(to_warp(sorted_counts), to_warp(offsets), inclusive=True)
    total = int(offsets[-1]) if n else 0
    n_blocks = view.blocks_x * view.blocks_y
    ranges = torch.empty(n_blocks, 2, **i32)
    to_warp(ranges).zero_()
    keys = torch.empty(2 * total, **i32)
    ids = torch.empty(2 * total, **i32)
    if total:
        launch.split(emit_kernel, n, [
            to_warp(order), to_warp(counts), to_warp(offsets), to_warp(rects, wp.vec4i), view.blocks_x,
            to_warp(keys), to_warp(ids)])
        wp.utils.radix_sort_pairs(to_warp(keys), to_warp(ids), total, end_bit=max(1, (n_blocks - 1).bit_length()))
        launch.split(block_ranges_kernel, total, [to_warp(keys), total, to_warp(ranges)])
    return ranges, ids


class RasterizeFunction(torch.autograd.Function):
    """Projection + binning + compositing, with the hand-written backward of both."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, means2d, background, view, width, height):
        launch = WarpLauncher(means.device)
        with launch.as_current():
            nc, npix = colors.shape[1], width * height
            f32, i32 = dict(dtype=torch.float32, device=means.device), dict(dtype=torch.int32, device=means.device)
            splats, radii, rects, counts, order = _project(launch, means, quats, scales, opacities, means2d, view)
            ranges, ids = _bin(launch, order, counts, rects, view)
            groups = (nc + 3) // 4
            colors4 = _grouped(launch, colors, groups)
            background4 = _grouped(launch, background[None], groups)
            image4 = torch.empty(npix, 4 * groups, **f32)
            image = torch.empty(npix, nc, **f32)
            alpha = torch.empty(npix, **f32)
            depth = torch.empty(npix, **f32)
            final_t = torch.empty(npix, **f32)
            last_ids = torch.empty(npix, **i32)
            n_touched = torch.empty(npix, **i32)
            median_ids = torch.empty(npix, **i32)
            launch.split(raster_forward_kernel, npix, [
                to_warp(ranges), to_warp(ids), to_warp(splats, vec8), _to_warp4(colors4), _to_warp4(background4)[0],
                width, view.blocks_x, _to_warp4(image4), to_warp(image), to_warp(alpha), to_warp(depth),
                to_warp(final_t), to_warp(last_ids), to_warp(n_touched), to_warp(median_ids)], PIXEL_PIECES)
            ctx.view, ctx.width, ctx.channels = view, width, nc
            ctx.set_materialize_grads(False)  # unused outputs read as stride-0 zeros below
            ctx.save_for_backward(
                means, quats, scales, colors4, background4, splats, radii, ranges, ids, final_t, last_ids)
            ctx.mark_non_differentiable(radii, n_touched, median_ids)
            shape = (height, width)
            return (image.view(*shape, nc), alpha.view(*shape, 1), depth.view(*shape, 1), radii, n_touched.view(shape),
                    median_ids.view(shape))

    @staticmethod
    def backward(ctx, g_image, g_alpha, g_depth, _g_radii, _g_touched, _g_median):
        means, quats, scales, colors4, background4, splats, radii, ranges, ids, final_t, last_ids = ctx.saved_tensors
        view, width, nc = ctx.view, ctx.width, ctx.channels
        launch = WarpLauncher(means.device)
        with launch.as_current():
            n, npix, groups = means.shape[0], final_t.shape[0], colors4.shape[1] // 4
            f32 = dict(dtype=torch.float32, device=means.device)
            max_parts = 1 + GRADIENT_PARTS_BYTES // max(1, 4 * n * (7 + 4 * groups))
            parts = launch.parts(npix, max_parts)
            # [part, Gaussian, …]: each thread of the split adds into its own slice
            sums = [torch.empty(parts, n, *shape, **f32) for shape in ((2,), (3,), (), (4 * groups,), ())]
            for t in sums:
                to_warp(t).zero_()
            grad4 = torch.empty(npix, 4 * groups, **f32)
            shared = [
                to_warp(ranges), to_warp(ids), to_warp(splats, vec8), _to_warp4(colors4), _to_warp4(background4)[0],
                width, view.blocks_x, to_warp(final_t), to_warp(last_ids),
                to_warp(_cotangent(g_image, (npix, nc), means)), _to_warp4(grad4),
                to_warp(_cotangent(g_alpha, (npix,), means)), to_warp(_cotangent(g_depth, (npix,), means))]
            launch.split(raster_backward_kernel, npix,
                         lambda part: shared + _gradient_arrays(*(t[part] for t in sums)), PIXEL_PIECES, max_parts)
            if parts > 1:
                launch.split(sum_gradient_parts_kernel, n, _gradient_arrays(*sums))
            g_means2d, g_conics, g_opacities, g_colors4, g_z = (t[0] for t in sums)
            g_colors = _ungrouped(launch, g_colors4, nc)
            g_means = torch.empty(n, 3, **f32)
            g_quats = torch.empty(n, 4, **f32)
            g_scales = torch.empty(n, 3, **f32)
            launch.split(project_backward_kernel, n, [
                to_warp(means, wp.vec3), to_warp(quats, wp.vec4), to_warp(scales, wp.vec3), view, to_warp(radii),
                to_warp(splats, vec8), to_warp(g_means2d, wp.vec2), to_warp(g_conics, wp.vec3), to_warp(g_z),
                to_warp(g_means, wp.vec3), to_warp(g_quats, wp.vec4), to_warp(g_scales, wp.vec3)])
            return g_means, g_quats, g_scales, g_opacities, g_colors, g_means2d, None, None, None, None


class SHColorFunction(torch.autograd.Function):
    """3DGS's view-dependent colour ``[N, 3]`` of SH coefficients held as DC ``[N, 1, 3]`` and rest ``[N, K−1, 3]``
    (the trainer's two parameters, so no ``[N, K, 3]`` concatenation per step), with its hand-written backward
    to the means (through the view direction) and both coefficient blocks. It replaces a torch einsum whose
    batched product of 1×16 rows and the basis's elementwise graph cost more than the rasterizer at 200k
    Gaussians (``docs/decisions.md``)."""

    @staticmethod
    def forward(ctx, means, sh_dc, sh_rest, center: tuple, count: int):
        launch = WarpLauncher(means.device)
        n = means.shape[0]
        colors = torch.empty(n, 3, dtype=torch.float32, device=means.device)
        rest = sh_rest if count else sh_rest.new_zeros(1, 1, 3)  # Warp takes no zero-width arrays
        centre = wp.vec3(*center)
        if n:
            launch.split(sh_color_kernel, n, [to_warp(means, wp.vec3), to_warp(sh_dc, wp.vec3), to_warp(rest, wp.vec3),
                                              count, centre, to_warp(colors, wp.vec3)])
        ctx.save_for_backward(means, sh_dc, rest)
        ctx.centre, ctx.count, ctx.rest_shape = centre, count, sh_rest.shape
        return colors

    @staticmethod
    def backward(ctx, grad_colors):
        means, sh_dc, rest = ctx.saved_tensors
        launch = WarpLauncher(means.device)
        n = means.shape[0]
        g_means = torch.empty_like(means)
        g_dc = torch.empty_like(sh_dc)
        g_rest = torch.empty(ctx.rest_shape, dtype=torch.float32, device=means.device)
        g_rest[:, ctx.count:] = 0.0  # the inactive degrees
        g_rest_arg = g_rest if ctx.count else rest  # the kernel writes none of it then
        if n:
            launch.split(sh_color_backward_kernel, n, [
                to_warp(means, wp.vec3), to_warp(sh_dc, wp.vec3), to_warp(rest, wp.vec3), ctx.count, ctx.centre,
                to_warp(grad_colors.float().contiguous(), wp.vec3), to_warp(g_means, wp.vec3),
                to_warp(g_dc, wp.vec3), to_warp(g_rest_arg, wp.vec3)])
        return g_means, g_dc, g_rest, None, None
