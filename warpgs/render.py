"""Differentiable Gaussian rendering, rendering contributions, and object-ID assignment.

``render`` composes the tile-based Warp rasteriser (``warpgs.kernels.raster``)
into one ``torch.autograd.Function``: forward projects, bins, radix-sorts and
composites; backward runs the hand-written compositing adjoint, then the
projection's adjoint. ``warpgs.kernels.reference.render`` is the dense
pure-torch twin the tests compare against.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import warp as wp

from .bridge import kernel_arg, to_warp, torch_stream
from .cameras import Cameras
from .checks import check_tensor, checked_range, values_trusted
from .gaussians import Gaussians
from .kernels import raster

__all__ = ["RenderOutput", "render", "rendering_contributions", "assign_object_ids"]


@dataclass
class RenderOutput:
    """Rendered images of C cameras.

    rgb: colour in [0, 1] (after background), (C, H, W, 3).
    alpha: accumulated opacity 1 - T, (C, H, W).
    depth: expected camera depth z [m] of the visible Gaussians
        (sum_j w_j z_j / alpha), 0 where nothing is drawn, (C, H, W).
    """

    rgb: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor


@dataclass
class _Setup:
    """Per-call camera-to-scene layout and image sizes, shared by forward and backward."""

    cams: Cameras
    scene_start: torch.Tensor  # (C,) first Gaussian of the scene camera c renders
    scene_count: torch.Tensor  # (C,) its number of Gaussians
    pairs_per_camera: int
    sh_degree: int
    background: torch.Tensor  # (3,)

    @property
    def tiles_x(self) -> int:
        return -(-self.cams.width // raster.TILE_SIZE)

    @property
    def tiles_per_image(self) -> int:
        return self.tiles_x * -(-self.cams.height // raster.TILE_SIZE)


def _camera_arrays(cams: Cameras):
    K = cams.K.float()
    intr = torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], dim=1).contiguous()
    return (kernel_arg(cams.w2c.float().contiguous(), wp.mat44), kernel_arg(intr, wp.vec4),
            kernel_arg(cams.centers.float().contiguous(), wp.vec3))


_PAIR_VECS = {"mean2d": wp.vec2, "conic": wp.vec3, "color": wp.vec3, "opacity": None, "depth": None}


def _project(setup: _Setup, means, quats, log_scales, logit_opacities, sh, wd, adjoint=None):
    """Launch the projection; returns the per-pair arrays, tile rectangles and tile counts.

    With ``adjoint`` = (the forward's pair arrays, their gradients, input gradients) it launches
    the adjoint instead, which replays the forward into the same pair arrays.
    """
    c, n = len(setup.cams), setup.pairs_per_camera
    dev = means.device
    if adjoint is None:
        # Uninitialised: the kernel writes every pair's tile count and the rest only where a
        # later stage reads it (pairs that touch a tile).
        pairs = {k: torch.empty(c, n, *([] if v is None else [v._length_]), device=dev) for k, v in _PAIR_VECS.items()}
    else:
        pairs, pair_grads, input_grads = adjoint
    rect = torch.empty(c, n, 4, dtype=torch.int32, device=dev)
    count = torch.empty(c, n, dtype=torch.int32, device=dev)
    inputs = [kernel_arg(means, wp.vec3), kernel_arg(quats, wp.vec4), kernel_arg(log_scales, wp.vec3),
              kernel_arg(logit_opacities), kernel_arg(sh, wp.vec3), *_camera_arrays(setup.cams),
              kernel_arg(setup.scene_start), kernel_arg(setup.scene_count), setup.sh_degree,
              setup.cams.width, setup.cams.height]
    outputs = [kernel_arg(pairs[k], v) for k, v in _PAIR_VECS.items()] + [kernel_arg(rect, wp.vec4i), kernel_arg(count)]
    if adjoint is None:
        wp.launch(raster.project_kernel, dim=(c, n), inputs=inputs, outputs=outputs, device=wd)
    else:
        vecs = [wp.vec3, wp.vec4, wp.vec3, None, wp.vec3]
        adj_inputs = [kernel_arg(t, v) for t, v in zip(input_grads, vecs)] + [None] * (len(inputs) - 5)
        adj_outputs = [kernel_arg(pair_grads[k], v) for k, v in _PAIR_VECS.items()] + [None, None]
        wp.launch(raster.project_kernel, dim=(c, n), inputs=inputs, outputs=outputs, adj_inputs=adj_inputs,
                  adj_outputs=adj_outputs, adjoint=True, device=wd)
    return pairs, rect, count


def _bin_and_sort(setup: _Setup, pairs, rect, count, wd):
    """Pair-tile intersections sorted by (image tile, depth); returns per-tile ranges and pair ids."""
    dev = rect.device
    flat = count.reshape(-1).to(torch.int64)
    offset = torch.cumsum(flat, 0) - flat
    total = int(flat.sum())
    keys = torch.empty(max(2 * total, 2), dtype=torch.int64, device=dev)
    values = torch.empty(max(2 * total, 2), dtype=torch.int32, device=dev)
    ranges = torch.zeros(len(setup.cams) * setup.tiles_per_image, 2, dtype=torch.int32, device=dev)
    if total:
        depth_bits = pairs["depth"].view(torch.int32)  # positive floats sort like their bit patterns
        wp.launch(raster.tile_keys_kernel, dim=tuple(count.shape),
                  inputs=[kernel_arg(rect, wp.vec4i), kernel_arg(offset.view(count.shape)), kernel_arg(count),
                          kernel_arg(depth_bits), setup.tiles_x, setup.tiles_per_image],
                  outputs=[kernel_arg(keys), kernel_arg(values)], device=wd)
        # The sort passes cover the depth bits and the tile id's bits only (8 bits a pass).
        tile_bits = (len(setup.cams) * setup.tiles_per_image - 1).bit_length()
        wp.utils.radix_sort_pairs(to_warp(keys), to_warp(values), total, end_bit=32 + tile_bits)
        wp.launch(raster.tile_ranges_kernel, dim=total, inputs=[kernel_arg(keys), total],
                  outputs=[kernel_arg(ranges, wp.vec2i)], device=wd)
    return ranges, values[:max(total, 1)]


def _flat(t: torch.Tensor, dtype=None):
    return kernel_arg(t.reshape(-1, *t.shape[2:]), dtype)


def _composite(setup: _Setup, pairs, ranges, values, wd, labels=None, gamma=None):
    """rgb, alpha, expected depth, final transmittance and last contributor of every pixel."""
    c, h, w = len(setup.cams), setup.cams.height, setup.cams.width
    dev = ranges.device
    rgb = torch.empty(c, h, w, 3, device=dev)
    alpha, depth, final_t = torch.empty(3, c, h, w, device=dev).unbind(0)
    last = torch.empty(c, h, w, dtype=torch.int32, device=dev)
    if labels is None:
        labels = torch.zeros(0, 0, 0, dtype=torch.int32, device=dev)
        gamma = torch.zeros(0, 0, 0, device=dev)
    wp.launch(raster.rasterize_forward_kernel, dim=(c * setup.tiles_per_image, raster.TILE_PIXELS),
              inputs=[kernel_arg(ranges, wp.vec2i), kernel_arg(values), _flat(pairs["mean2d"], wp.vec2),
                      _flat(pairs["conic"], wp.vec3), _flat(pairs["color"], wp.vec3), _flat(pairs["opacity"]),
                      _flat(pairs["depth"]), wp.vec3(*setup.background.tolist()), setup.tiles_x,
                      setup.tiles_per_image, kernel_arg(labels), setup.pairs_per_camera, kernel_arg(setup.scene_start)],
              outputs=[kernel_arg(rgb, wp.vec3), kernel_arg(alpha), kernel_arg(depth), kernel_arg(final_t),
                       kernel_arg(last), kernel_arg(gamma)],
              block_dim=raster.TILE_PIXELS, device=wd)
    return rgb, alpha, depth, final_t, last


def _zeros_like_each(tensors) -> list[torch.Tensor]:
    """Zeroed tensors shaped like ``tensors``, views of one buffer (one fill instead of one each)."""
    flat = torch.zeros(sum(t.numel() for t in tensors), device=tensors[0].device)
    return [part.view(t.shape) for part, t in zip(flat.split([t.numel() for t in tensors]), tensors)]


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, setup, means, quats, log_scales, logit_opacities, sh):
        with torch_stream(means.device) as wd:
            pairs, rect, count = _project(setup, means, quats, log_scales, logit_opacities, sh, wd)
            ranges, values = _bin_and_sort(setup, pairs, rect, count, wd)
            rgb, alpha, depth, final_t, last = _composite(setup, pairs, ranges, values, wd)
        ctx.setup = setup
        ctx.pairs = pairs
        ctx.save_for_backward(means, quats, log_scales, logit_opacities, sh, ranges, values, final_t, depth, last)
        return rgb, alpha, depth

    @staticmethod
    def backward(ctx, grad_rgb, grad_alpha, grad_depth):
        means, quats, log_scales, logit_opacities, sh, ranges, values, final_t, depth, last = ctx.saved_tensors
        setup, pairs = ctx.setup, ctx.pairs
        c, h, w = final_t.shape
        grads = dict(zip(pairs, _zeros_like_each(list(pairs.values()))))
        input_grads = _zeros_like_each([means, quats, log_scales, logit_opacities, sh])
        with torch_stream(means.device) as wd:
            wp.launch(raster.rasterize_backward_kernel, dim=(c * setup.tiles_per_image, raster.TILE_PIXELS),
                      inputs=[kernel_arg(ranges, wp.vec2i), kernel_arg(values), _flat(pairs["mean2d"], wp.vec2),
                              _flat(pairs["conic"], wp.vec3), _flat(pairs["color"], wp.vec3),
                              _flat(pairs["opacity"]), _flat(pairs["depth"]), wp.vec3(*setup.background.tolist()),
                              setup.tiles_x, setup.tiles_per_image, kernel_arg(final_t), kernel_arg(depth),
                              kernel_arg(last), kernel_arg(grad_rgb.contiguous(), wp.vec3),
                              kernel_arg(grad_alpha.contiguous()), kernel_arg(grad_depth.contiguous())],
                      outputs=[_flat(grads["mean2d"], wp.vec2), _flat(grads["conic"], wp.vec3),
                               _flat(grads["color"], wp.vec3), _flat(grads["opacity"]), _flat(grads["depth"])],
                      device=wd)
            _project(setup, means, quats, log_scales, logit_opacities, sh, wd, adjoint=(pairs, grads, input_grads))
        return (None, *input_grads)


def _setup(gaussians, cameras, background, sh_degree, camera_scenes) -> tuple[_Setup, Gaussians]:
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"gaussians: expected warpgs.Gaussians, got {type(gaussians).__name__}")
    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras: expected warpgs.Cameras, got {type(cameras).__name__}")
    if cameras.device != gaussians.device:
        raise ValueError(f"cameras: on device {cameras.device}, expected {gaussians.device} (the Gaussians' device)")
    dev = gaussians.device
    if background is None:
        background = torch.zeros(3)
    background = check_tensor("background", background, (3,)).detach().float().cpu()
    if sh_degree is None:
        sh_degree = gaussians.sh_degree
    if not isinstance(sh_degree, int) or not 0 <= sh_degree <= gaussians.sh_degree:
        raise ValueError(f"sh_degree: expected an int in 0..{gaussians.sh_degree} (the Gaussians' degree), got {sh_degree!r}")
    b, c, n = gaussians.num_scenes, len(cameras), len(gaussians)
    # What the launches need on the host, read in one go (each read waits for the device): the
    # range of given camera_scenes (a value check) and the largest packed scene.
    check_range = camera_scenes is not None and c > 0 and not values_trusted()
    if camera_scenes is None:
        if c % b:
            raise ValueError(f"cameras: {c} cameras cannot be split evenly over {b} packed scenes; pass camera_scenes")
        camera_scenes = torch.arange(b, device=dev).repeat_interleave(c // b)
    camera_scenes = check_tensor("camera_scenes", camera_scenes, (c,), dtypes=(torch.int64,), device=dev)
    reads = list(torch.aminmax(camera_scenes)) if check_range else []
    if b > 1:
        reads.append((gaussians.offsets[1:] - gaussians.offsets[:-1]).max())
    values = torch.stack(reads).tolist() if reads else []
    if check_range and (values[0] < 0 or values[1] >= b):
        raise ValueError(f"camera_scenes: values must lie in [0, {b}) (the packed scenes)")
    if b > 1:
        off = gaussians.offsets
        start = off[camera_scenes].to(torch.int32)
        count = (off[camera_scenes + 1] - off[camera_scenes]).to(torch.int32)
        largest = values[-1]
    else:  # no device tensor to index (torch.tensor to the device would wait for it, too)
        start = torch.zeros(c, dtype=torch.int32, device=dev)
        count = torch.full((c,), n, dtype=torch.int32, device=dev)
        largest = n
    setup = _Setup(cameras, start, count, max(largest, 1), sh_degree, background)
    return setup, gaussians.to(dtype=torch.float32)


def render(gaussians: Gaussians, cameras: Cameras, background=None, sh_degree: int | None = None,
           camera_scenes=None) -> RenderOutput:
    """Render Gaussians into every camera; differentiable in all Gaussian fields.

    Args:
        gaussians: one scene or a packed batch (computed in float32).
        cameras: C cameras of one image size, on the Gaussians' device.
        background: (3,) colour behind the Gaussians; black by default.
        sh_degree: SH degree to evaluate (<= the Gaussians' degree); all by default.
        camera_scenes: (C,) int64 scene each camera renders. Default: one scene -> all
            cameras; B packed scenes -> consecutive groups of C / B cameras.

    Returns:
        :class:`RenderOutput` with rgb (C, H, W, 3), alpha (C, H, W), depth (C, H, W).
    """
    setup, g = _setup(gaussians, cameras, background, sh_degree, camera_scenes)
    rgb, alpha, depth = _Rasterize.apply(setup, g.means.contiguous(), g.quats.contiguous(),
                                         g.log_scales.contiguous(), g.logit_opacities.contiguous(),
                                         g.sh.contiguous())
    return RenderOutput(rgb, alpha, depth)


def rendering_contributions(gaussians: Gaussians, cameras: Cameras, labels, num_objects: int,
                            camera_scenes=None) -> torch.Tensor:
    """Gamma (N, C, M): per Gaussian, view and object, the largest contribution alpha T
    the Gaussian makes to any pixel of that object's mask (paper Sec. 3.4).

    Args:
        labels: (C, H, W) int label images, 0 = background, 1..M = objects.
        num_objects: M.
    Rows of Gaussians a camera does not render (other packed scenes) stay 0.
    """
    if isinstance(num_objects, bool) or not isinstance(num_objects, int) or num_objects < 1:
        raise ValueError(f"num_objects: expected an int >= 1, got {num_objects!r}")
    setup, g = _setup(gaussians, cameras, None, None, camera_scenes)
    c, h, w = len(cameras), cameras.height, cameras.width
    labels = check_tensor("labels", labels, (c, h, w), dtypes=(torch.int32, torch.int64, torch.uint8, torch.int16),
                          device=g.device)
    span = checked_range(labels)
    if span and (span[0] < 0 or span[1] > num_objects):
        raise ValueError(f"labels: values must lie in 0..num_objects={num_objects}")
    gamma = torch.zeros(len(g), c, num_objects, device=g.device)
    with torch.no_grad(), torch_stream(g.device) as wd:
        fields = [t.contiguous() for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh)]
        pairs, rect, count = _project(setup, *fields, wd)
        ranges, values = _bin_and_sort(setup, pairs, rect, count, wd)
        _composite(setup, pairs, ranges, values, wd, labels.to(torch.int32).contiguous(), gamma)
    return gamma


def assign_object_ids(gamma, mode: str = "vote", temperature: float = 1.0) -> torch.Tensor:
    """Object IDs from rendering contributions Gamma (N, C, M).

    ``mode="vote"``: each view votes for its argmax object (views where the
    Gaussian's Gamma is all zero abstain); the majority wins, ties broken by the
    total score over views. Returns (N,) int64 object index 0..M-1, or -1 for
    Gaussians no view saw in any mask (background: drop them).

    ``mode="soft"``: softmax over objects of Gamma summed over views, divided by
    ``temperature``. Returns (N, M).
    """
    gamma = check_tensor("gamma", gamma, (None, None, None))
    if mode == "soft":
        if not temperature > 0:
            raise ValueError(f"temperature: expected > 0, got {temperature!r}")
        return torch.softmax(gamma.sum(1) / temperature, dim=1)
    if mode != "vote":
        raise ValueError(f"mode: expected 'vote' or 'soft', got {mode!r}")
    n, c, m = gamma.shape
    best = gamma.argmax(dim=2)  # (N, C)
    seen = gamma.amax(dim=2) > 0
    votes = torch.zeros(n, m, dtype=gamma.dtype, device=gamma.device)
    votes.scatter_add_(1, best, seen.to(gamma.dtype))
    total = gamma.sum(1)
    # Votes are integers; the total score, scaled into [0, 0.5), only breaks ties.
    key = votes + 0.5 * total / (total.amax(dim=1, keepdim=True) + 1e-12) * (votes > 0)
    ids = key.argmax(dim=1)
    return torch.where(seen.any(dim=1), ids, torch.full_like(ids, -1))
