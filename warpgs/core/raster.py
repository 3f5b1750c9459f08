"""Differentiable Gaussian rendering, rendering contributions, and object-ID assignment: the torch-facing
op of the rasteriser ``warpgs.kernels.raster`` (hence the module's name; users call ``warpgs.render``).

``render`` composes the tile-based Warp rasteriser into one
``torch.autograd.Function``: forward projects, bins, radix-sorts and
composites; backward runs the hand-written compositing adjoint, then the
projection's adjoint. ``warpgs.kernels.reference.render`` is the dense
pure-torch twin the tests compare against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import warp as wp

from ..kernels import raster
from ..kernels.launch import launch
from ..utils.bridge import kernel_arg, to_warp, torch_stream
from ..utils.checks import check_int, check_tensor, checked_range, values_trusted
from .cameras import Cameras
from .gaussians import Gaussians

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
    scene_start: torch.Tensor | None  # (C,) first Gaussian of the scene camera c renders; None: one scene
    scene_count: torch.Tensor | None  # (C,) its number of Gaussians
    pairs_per_camera: int
    sh_degree: int
    background: wp.vec3

    @property
    def tiles_x(self) -> int:
        return -(-self.cams.width // raster.TILE_SIZE)

    @property
    def tiles_per_image(self) -> int:
        return self.tiles_x * -(-self.cams.height // raster.TILE_SIZE)

    @property
    def num_pairs(self) -> int:
        return len(self.cams) * self.pairs_per_camera


def _camera_args(cams: Cameras) -> dict:
    """The projection's camera arrays (w2c, fx fy cx cy, centres), built once per Cameras: the
    training loop renders the same cameras K times, and at 100k Gaussians the host is the bottleneck."""
    def build(cams):
        K = cams.K.float()
        intr = torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], dim=1).contiguous()
        return {"w2c": kernel_arg(cams.w2c.float().contiguous(), wp.mat44), "intrinsics": kernel_arg(intr, wp.vec4),
                "centers": kernel_arg(cams.centers.float().contiguous(), wp.vec3)}
    return cams.derived("raster_camera_args", build)


# The fields the projection reads (its parameters, in the order of ``_fields``), with their Warp dtypes.
_FIELD_DTYPES = {"means": wp.vec3, "quats": wp.vec4, "log_scales": wp.vec3, "logit_opacities": None, "sh": wp.vec3}
# The per-pair arrays the projection writes and the compositing reads, flat over (camera, Gaussian);
# their gradients are the compositing adjoint's parameters grad_<name>.
_PAIR_FIELDS = {"mean2d": wp.vec2, "conic": wp.vec3, "color": wp.vec3, "opacity": None, "depth": None}


def _field_args(tensors, dtypes: dict) -> dict:
    """Launch arguments by parameter name: ``tensors`` in the order of ``dtypes``' names, as their dtypes."""
    return {name: kernel_arg(t, dtype) for (name, dtype), t in zip(dtypes.items(), tensors)}


def _views_of_one_buffer(shapes, device, zero: bool, dtype=torch.float32) -> list[torch.Tensor]:
    """Contiguous tensors of ``shapes``, views of one allocation (one fill or none instead of one each)."""
    sizes = [math.prod(s) for s in shapes]
    buffer = (torch.zeros if zero else torch.empty)(sum(sizes), dtype=dtype, device=device)
    return [part.view(s) for part, s in zip(buffer.split(sizes), shapes)]


def _optional_arg(t: torch.Tensor | None, dtype=None):
    """A launch argument, or a null array (shape 0: the kernels read it as absent) for None."""
    return None if t is None else kernel_arg(t, dtype)


def _pair_shapes(rows: int) -> list[tuple]:
    return [(rows, *([] if v is None else [v._length_])) for v in _PAIR_FIELDS.values()]


@dataclass
class _Projection:
    """The projection's launch arguments by parameter name (kept for its adjoint) and its per-pair outputs."""

    inputs: dict
    outputs: dict  # the pair arrays (_PAIR_FIELDS), tile_rect, tile_count
    pairs: dict[str, torch.Tensor]  # _PAIR_FIELDS' tensors
    tile_count: torch.Tensor

    @property
    def pair_args(self) -> dict:
        return {name: self.outputs[name] for name in _PAIR_FIELDS}


def _project(setup: _Setup, fields, wd) -> _Projection:
    """Launch the projection of ``fields`` (means, quats, log_scales, logit_opacities, sh)."""
    dev = fields[0].device
    m = setup.num_pairs
    # Uninitialised: the kernel writes every pair's tile count and the rest only where a
    # later stage reads it (pairs that touch a tile).
    pairs = dict(zip(_PAIR_FIELDS, _views_of_one_buffer(_pair_shapes(m), dev, zero=False)))
    rect, count = _views_of_one_buffer([(m, 4), (m,)], dev, zero=False, dtype=torch.int32)
    inputs = {**_field_args(fields, _FIELD_DTYPES), **_camera_args(setup.cams),
              "scene_start": _optional_arg(setup.scene_start), "scene_count": _optional_arg(setup.scene_count),
              "sh_degree": setup.sh_degree, "width": setup.cams.width, "height": setup.cams.height,
              "pairs_per_camera": setup.pairs_per_camera}
    outputs = {**_field_args(pairs.values(), _PAIR_FIELDS), "tile_rect": kernel_arg(rect, wp.vec4i),
               "tile_count": kernel_arg(count)}
    launch(raster.project_kernel, dim=m, inputs=inputs, outputs=outputs, device=wd)
    return _Projection(inputs, outputs, pairs, count)


def _bin_and_sort(setup: _Setup, proj: _Projection, wd):
    """Pair-tile intersections sorted by (image tile, depth); returns per-tile ranges and pair ids."""
    dev = proj.tile_count.device
    tile_end = torch.cumsum(proj.tile_count, 0, dtype=torch.int64)
    ranges = torch.zeros(len(setup.cams) * setup.tiles_per_image, 2, dtype=torch.int32, device=dev)
    total = int(tile_end[-1])  # the one host read: it sizes the sort
    keys = torch.empty(max(2 * total, 2), dtype=torch.int64, device=dev)
    values = torch.empty(max(2 * total, 2), dtype=torch.int32, device=dev)
    if total:
        depth_bits = proj.pairs["depth"].view(torch.int32)  # positive floats sort like their bit patterns
        launch(raster.tile_keys_kernel, dim=setup.num_pairs,
               inputs={"tile_rect": proj.outputs["tile_rect"], "tile_end": kernel_arg(tile_end),
                       "tile_count": proj.outputs["tile_count"], "depth_bits": kernel_arg(depth_bits),
                       "pairs_per_camera": setup.pairs_per_camera, "tiles_x": setup.tiles_x,
                       "tiles_per_image": setup.tiles_per_image},
               outputs={"keys": kernel_arg(keys), "values": kernel_arg(values)}, device=wd)
        # The sort passes cover the depth bits and the tile id's bits only (8 bits a pass).
        tile_bits = (len(setup.cams) * setup.tiles_per_image - 1).bit_length()
        wp.utils.radix_sort_pairs(to_warp(keys), to_warp(values), total, end_bit=32 + tile_bits)
        launch(raster.tile_ranges_kernel, dim=total, inputs={"keys": kernel_arg(keys), "count": total},
               outputs={"ranges": kernel_arg(ranges, wp.vec2i)}, device=wd)
    return ranges, values[:max(total, 1)]


@dataclass
class _Images:
    """The compositing's outputs, and the arguments its adjoint launch shares with it."""

    rgb: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
    list_args: dict  # tile ranges, sorted pair ids and the pair arrays, by parameter name
    final_t_arg: object  # final transmittance (C, H, W)
    last_arg: object  # one past the last contributor (C, H, W)


def _composite(setup: _Setup, proj: _Projection, ranges, values, wd, labels=None, gamma=None) -> _Images:
    """rgb, alpha, expected depth, final transmittance and last contributor of every pixel."""
    c, h, w = len(setup.cams), setup.cams.height, setup.cams.width
    dev = ranges.device
    rgb, alpha, depth, final_t = _views_of_one_buffer([(c, h, w, 3), (c, h, w), (c, h, w), (c, h, w)], dev, zero=False)
    last = torch.empty(c, h, w, dtype=torch.int32, device=dev)
    list_args = {"ranges": kernel_arg(ranges, wp.vec2i), "values": kernel_arg(values), **proj.pair_args}
    final_t_arg, last_arg = kernel_arg(final_t), kernel_arg(last)
    # A CPU block is one thread unless Warp runs CPU blocks (its fibers, as some tests do).
    blocks = dev.type == "cuda" or wp.config.enable_cpu_blocks
    kernel = raster.rasterize_forward_kernel if blocks else raster.rasterize_forward_cpu_kernel
    launch(kernel, dim=(c * setup.tiles_per_image, raster.TILE_PIXELS),
           inputs={**list_args, **_tile_args(setup), "labels": _optional_arg(labels),
                   "pairs_per_camera": setup.pairs_per_camera, "scene_start": _optional_arg(setup.scene_start)},
           outputs={"rgb": kernel_arg(rgb, wp.vec3), "alpha": kernel_arg(alpha), "depth_out": kernel_arg(depth),
                    "final_t": final_t_arg, "last": last_arg, "gamma": _optional_arg(gamma)},
           block_dim=raster.TILE_PIXELS, device=wd)
    return _Images(rgb, alpha, depth, list_args, final_t_arg, last_arg)


def _tile_args(setup: _Setup) -> dict:
    """The compositing's (and its adjoint's) background and image tiling arguments."""
    return {"background": setup.background, "tiles_x": setup.tiles_x, "tiles_per_image": setup.tiles_per_image}


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, setup, *fields):
        with torch_stream(fields[0].device) as wd:
            proj = _project(setup, fields, wd)
            ranges, values = _bin_and_sort(setup, proj, wd)
            images = _composite(setup, proj, ranges, values, wd)
        # The launch arguments are kept for the backward (they hold their tensors). Tensors
        # go through save_for_backward: the inputs, so that autograd refuses a backward after
        # they were changed in place, and the depth output, which ctx must not hold itself
        # (an output refers to ctx: a cycle only the garbage collector would free).
        ctx.setup, ctx.proj = setup, proj
        ctx.list_args, ctx.final_t_arg, ctx.last_arg = images.list_args, images.final_t_arg, images.last_arg
        ctx.save_for_backward(*fields, images.depth)
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None: no zero images
        return images.rgb, images.alpha, images.depth

    @staticmethod
    def backward(ctx, grad_rgb, grad_alpha, grad_depth):
        *fields, depth = ctx.saved_tensors
        setup, proj = ctx.setup, ctx.proj
        c = len(setup.cams)
        # The pair gradients and the input gradients: one zeroed allocation.
        grads = _views_of_one_buffer(_pair_shapes(setup.num_pairs) + [t.shape for t in fields], fields[0].device,
                                     zero=True)
        pair_grads = _field_args(grads, _PAIR_FIELDS)
        input_grads = grads[len(_PAIR_FIELDS):]
        with torch_stream(fields[0].device) as wd:
            launch(raster.rasterize_backward_kernel, dim=(c * setup.tiles_per_image, raster.TILE_PIXELS),
                   inputs={**ctx.list_args, **_tile_args(setup), "final_t": ctx.final_t_arg,
                           "depth_out": kernel_arg(depth), "last": ctx.last_arg, "grad_rgb": _optional_arg(grad_rgb),
                           "grad_alpha": _optional_arg(grad_alpha), "grad_depth_out": _optional_arg(grad_depth)},
                   outputs={f"grad_{name}": arg for name, arg in pair_grads.items()},
                   block_dim=raster.TILE_PIXELS, device=wd)
            # The projection's adjoint replays the forward into the forward's own outputs; the
            # Gaussians' fields get gradients, the cameras and tile outputs none.
            launch(raster.project_kernel, dim=setup.num_pairs, inputs=proj.inputs, outputs=proj.outputs,
                   adj_inputs=_field_args(input_grads, _FIELD_DTYPES), adj_outputs=pair_grads, adjoint=True,
                   device=wd)
        return (None, *input_grads)


def _setup(gaussians, cameras, background, sh_degree, camera_scenes) -> tuple[_Setup, Gaussians]:
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"gaussians: expected warpgs.Gaussians, got {type(gaussians).__name__}")
    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras: expected warpgs.Cameras, got {type(cameras).__name__}")
    if cameras.device != gaussians.device:
        raise ValueError(f"cameras: on device {cameras.device}, expected {gaussians.device} (the Gaussians' device)")
    dev = gaussians.device
    if background is not None:
        background = wp.vec3(*check_tensor("background", background, (3,)).detach().float().cpu().tolist())
    if sh_degree is None:
        sh_degree = gaussians.sh_degree
    sh_degree = check_int("sh_degree", sh_degree, 0, gaussians.sh_degree, why="the Gaussians' degree")
    b, c, n = gaussians.num_scenes, len(cameras), len(gaussians)
    # What the launches need on the host, read in one go (each read waits for the device): the
    # range of given camera_scenes (a value check) and the largest packed scene.
    check_range = camera_scenes is not None and not values_trusted()  # Cameras hold C >= 1
    if camera_scenes is None:
        if c % b:
            raise ValueError(f"cameras: {c} cameras cannot be split evenly over {b} packed scenes; pass camera_scenes")
        if b > 1:
            camera_scenes = torch.arange(b, device=dev).repeat_interleave(c // b)
    else:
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
    else:  # the kernels read absent scene arrays as one scene that every camera renders
        start = count = None
        largest = n
    setup = _Setup(cameras, start, count, max(largest, 1), sh_degree,
                   wp.vec3(0.0, 0.0, 0.0) if background is None else background)
    return setup, gaussians.to(dtype=torch.float32)


def _fields(g: Gaussians) -> list[torch.Tensor]:
    """The fields the projection reads, in its argument order."""
    return [t.contiguous() for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh)]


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
    rgb, alpha, depth = _Rasterize.apply(setup, *_fields(g))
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
    num_objects = check_int("num_objects", num_objects)
    setup, g = _setup(gaussians, cameras, None, None, camera_scenes)
    c, h, w = len(cameras), cameras.height, cameras.width
    labels = check_tensor("labels", labels, (c, h, w), dtypes=(torch.int32, torch.int64, torch.uint8, torch.int16),
                          device=g.device)
    span = checked_range(labels)
    if span and (span[0] < 0 or span[1] > num_objects):
        raise ValueError(f"labels: values must lie in 0..num_objects={num_objects}")
    gamma = torch.zeros(len(g), c, num_objects, device=g.device)
    with torch.no_grad(), torch_stream(g.device) as wd:
        proj = _project(setup, _fields(g), wd)
        ranges, values = _bin_and_sort(setup, proj, wd)
        _composite(setup, proj, ranges, values, wd, labels.to(torch.int32).contiguous(), gamma)
    return gamma


# Neighbourhood majority over hard ids: a Gaussian's id is the commonest among its ID_NEIGHBOURS nearest
# Gaussians within ID_RADIUS (itself included; ties keep its own). Against the objects' boxes in gt/, it
# takes the other engine's fixture scene from 8.5 % wrong ids to 0 % and moves default-v6's and
# default-cross-v2's test scenes by < 0.3 points (7.9 -> 8.2 %, 9.5 -> 9.3 %).
ID_NEIGHBOURS = 15
ID_RADIUS = 0.05  # [m]


def denoising_stages(means: torch.Tensor, k: int = ID_NEIGHBOURS, radius: float = ID_RADIUS) -> int:
    """The knn stages :func:`denoise_object_ids` plans for ``means`` (one host read): a plan to pass it
    as ``stages`` for other point sets of the same density, such as a scene's other frames."""
    from .ops import knn_stages

    means = check_tensor("means", means, (None, 3))
    return knn_stages(means, min(k, len(means)), radius)


def denoise_object_ids(means: torch.Tensor, object_ids: torch.Tensor, k: int = ID_NEIGHBOURS,
                       radius: float = ID_RADIUS, stages: int | None = None) -> torch.Tensor:
    """Hard ids (N,) int64 voted again by each Gaussian's ``k`` nearest Gaussians within ``radius``
    (``stages``: the knn's, as :func:`denoising_stages` plans them; None plans them here).

    A Gaussian that a few views' noise gave another object's id sits among its own object's
    Gaussians; moved by the other object's pose (a rolling ball's turn, say) it would land far from
    both. The majority of its neighbourhood puts it back; an id held by a coherent patch stays.
    """
    from .ops import knn

    means = check_tensor("means", means, (None, 3))
    object_ids = check_tensor("object_ids", object_ids, (len(means),), dtypes=(torch.int64,), device=means.device)
    if not len(means):
        return object_ids
    span = checked_range(object_ids)
    if span[0] < 0:
        raise ValueError(f"object_ids: expected ids >= 0, got values in {span[0]}..{span[1]}")
    idx, _ = knn(means, min(k, len(means)), radius, stages=stages)
    valid = idx >= 0
    neighbour_ids = object_ids[idx.clamp_min(0)]
    m = int(span[1]) + 1
    counts = torch.zeros(len(means), m, dtype=torch.float32, device=means.device)
    counts.scatter_add_(1, neighbour_ids, valid.to(torch.float32))
    counts.scatter_add_(1, object_ids[:, None], torch.full((len(means), 1), 0.5, device=means.device))
    return counts.argmax(dim=1)


# A view votes only where the Gaussian's best Gamma reaches this share of its best over views. Against the
# objects' boxes in gt/: 22 % -> 8.5 % wrong ids on the other engine's fixture scene, 10.0 % -> 9.5 % on
# default-cross-v2's test scenes, 7.5 % -> 7.9 % on default-v6's.
VOTE_MIN_SHARE = 0.25


def assign_object_ids(gamma, mode: str = "vote", temperature: float = 1.0,
                      min_share: float = VOTE_MIN_SHARE) -> torch.Tensor:
    """Object IDs from rendering contributions Gamma (N, C, M).

    ``mode="vote"``: each view votes for its argmax object; the majority wins, ties broken by the
    total score over views. A view abstains where the Gaussian's best Gamma in it is below
    ``min_share`` times its best over all views: a Gaussian hidden behind another object still adds
    a little (its alpha times the occluder's transmittance) to the occluder's mask, and those views
    would outvote the ones that see it (``min_share=0``: only all-zero views abstain, the paper's
    vote). Returns (N,) int64 object index 0..M-1, or -1 for Gaussians no view saw in any mask
    (background: drop them).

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
    if not 0.0 <= min_share <= 1.0:
        raise ValueError(f"min_share: expected a number in [0, 1], got {min_share!r}")
    n, c, m = gamma.shape
    best = gamma.argmax(dim=2)  # (N, C)
    strength = gamma.amax(dim=2)
    seen = (strength > 0) & (strength >= min_share * strength.amax(dim=1, keepdim=True))
    votes = torch.zeros(n, m, dtype=gamma.dtype, device=gamma.device)
    votes.scatter_add_(1, best, seen.to(gamma.dtype))
    total = gamma.sum(1)
    # Votes are integers; the total score, scaled into [0, 0.5), only breaks ties.
    key = votes + 0.5 * total / (total.amax(dim=1, keepdim=True) + 1e-12) * (votes > 0)
    ids = key.argmax(dim=1)
    return torch.where(seen.any(dim=1), ids, torch.full_like(ids, -1))
