"""warpgs.step(): one learned dynamics step on Warp arrays, for other Warp simulations.

Like a newton solver, ``step(model, state_in, state_out)`` reads ``state_in``
and writes only ``state_out``; the caller swaps the two. One step advances one
video frame (1/30 s): a host simulation with a smaller dt calls it once per
frame interval. Arrays are shared with torch without copies (only the
quaternion order changes at the boundary), and nothing is copied to the host.

On CUDA, ``step(..., graph=True)`` captures the step in a CUDA graph on its first
call for a pair of states and replays it afterwards: one launch instead of ~570,
which is most of a step's time below ~100k Gaussians. See :func:`step`.
"""

from __future__ import annotations

import warnings
import weakref
from dataclasses import dataclass

import torch
import warp as wp

from ..core.arrays import tape_call
from ..core.gaussians import Gaussians
from ..utils.bridge import active_tape, torch_on_warp_stream, warp_device, wxyz_to_xyzw, xyzw_to_wxyz
from .dynamics import DynamicsModel
from .plan import StepPlan

__all__ = ["State", "step", "GRAPH_CHECK_STEPS"]

GRAPH_CHECK_STEPS = 64  # replays of a captured step between two reads of its plan's flags
GRAPH_CACHE_SIZE = 8  # captured steps kept per model (for 8 pairs of states); the oldest goes first


@dataclass
class State:
    """What changes from frame to frame.

    positions: Gaussian centres [m] at frames t-2, t-1, t, shape (3, N), wp.vec3.
    rotations: orientations at t, shape (N,), wp.quat (x, y, z, w: Warp's order).
    object_ids: object index per Gaussian, shape (N,), wp.int64; or soft
        membership, shape (N, M), float32.
    offsets: packed-scene boundaries, shape (B+1,), wp.int64; None for one scene.
    """

    positions: wp.array
    rotations: wp.array
    object_ids: wp.array
    offsets: wp.array | None = None

    @property
    def num_gaussians(self) -> int:
        return self.positions.shape[1]

    @classmethod
    def from_torch(cls, positions: torch.Tensor, quats_wxyz: torch.Tensor, object_ids: torch.Tensor,
                   offsets: torch.Tensor | None = None) -> "State":
        """A state owning copies of (3, N, 3) positions, (N, 4) w,x,y,z quaternions and ids."""
        warp_device(positions.device)
        pos = wp.from_torch(positions.detach().float().contiguous().clone(), dtype=wp.vec3)
        rot = wp.from_torch(wxyz_to_xyzw(quats_wxyz.detach().float()).contiguous(), dtype=wp.quat)
        ids = object_ids.detach().clone()
        ids = wp.from_torch(ids if ids.ndim == 1 else ids.float().contiguous())
        off = None if offsets is None else wp.from_torch(offsets.detach().clone())
        return cls(pos, rot, ids, off)

    @classmethod
    def from_gaussians(cls, gaussians: Gaussians, previous_means: torch.Tensor | None = None) -> "State":
        """A state at rest (or moving, given ``previous_means`` (2, N, 3) at t-2, t-1) from Gaussians with ids."""
        if gaussians.object_ids is None:
            raise ValueError("gaussians: object_ids are needed (assign them with wg.assign_object_ids)")
        means = gaussians.means.detach().float()
        if previous_means is None:
            previous_means = means.expand(2, -1, -1)
        if tuple(previous_means.shape) != (2, len(gaussians), 3):
            raise ValueError(f"previous_means: expected shape (2, {len(gaussians)}, 3), "
                             f"got {tuple(previous_means.shape)}")
        positions = torch.cat([previous_means.to(means), means[None]])
        return cls.from_torch(positions, gaussians.quats, gaussians.object_ids, gaussians.offsets)

    def zeros_like(self) -> "State":
        """A state of the same shapes (for ``state_out``)."""
        return State(wp.zeros_like(self.positions), wp.zeros_like(self.rotations), wp.clone(self.object_ids),
                     None if self.offsets is None else wp.clone(self.offsets))


def _check_state(name: str, s: State, device) -> None:
    if not isinstance(s, State):
        raise TypeError(f"{name}: expected warpgs.State, got {type(s).__name__}")
    if s.positions.dtype != wp.vec3 or s.positions.ndim != 2 or s.positions.shape[0] != 3:
        raise ValueError(f"{name}.positions: expected a (3, N) wp.vec3 array, "
                         f"got {s.positions.dtype} {s.positions.shape}")
    n = s.positions.shape[1]
    if s.rotations.dtype != wp.quat or s.rotations.shape != (n,):
        raise ValueError(f"{name}.rotations: expected a ({n},) wp.quat array, "
                         f"got {s.rotations.dtype} {s.rotations.shape}")
    if s.object_ids.shape[0] != n:
        raise ValueError(f"{name}.object_ids: expected {n} rows, got {s.object_ids.shape}")
    for field in ("positions", "rotations", "object_ids"):
        if getattr(s, field).device != device:
            raise ValueError(f"{name}.{field}: on {getattr(s, field).device}, expected the model's device {device}")


@dataclass
class _Views:
    """Torch views of a step's arrays (no copies)."""

    positions: torch.Tensor
    rotations_xyzw: torch.Tensor
    object_ids: torch.Tensor
    offsets: torch.Tensor | None
    out_positions: torch.Tensor
    out_rotations_xyzw: torch.Tensor
    out_object_ids: torch.Tensor | None  # None where state_out shares state_in's ids

    @classmethod
    def of(cls, state_in: State, state_out: State) -> "_Views":
        shared_ids = state_out.object_ids.ptr == state_in.object_ids.ptr
        return cls(wp.to_torch(state_in.positions), wp.to_torch(state_in.rotations), wp.to_torch(state_in.object_ids),
                   None if state_in.offsets is None else wp.to_torch(state_in.offsets),
                   wp.to_torch(state_out.positions), wp.to_torch(state_out.rotations),
                   None if shared_ids else wp.to_torch(state_out.object_ids))


def _step_on_tape(model: DynamicsModel, state_in: State, state_out: State) -> State:
    if state_out.positions.ptr == state_in.positions.ptr or state_out.rotations.ptr == state_in.rotations.ptr:
        raise ValueError("state_out: on a wp.Tape, state_out must not share arrays with state_in")
    v = _Views.of(state_in, state_out)

    def advance(x, q_xyzw):
        next_x, next_q = model(x, xyzw_to_wxyz(q_xyzw), v.object_ids, v.offsets)
        return torch.stack([x[1], x[2], next_x]), wxyz_to_xyzw(next_q)

    tape_call(advance, [state_in.positions, state_in.rotations], out=[state_out.positions, state_out.rotations])
    if v.out_object_ids is not None:
        v.out_object_ids.copy_(v.object_ids)
    return state_out


@dataclass
class _CapturedStep:
    graph: torch.cuda.CUDAGraph
    plan: StepPlan
    replays: int = 0


# Captured steps of each model, keyed by the arrays and parameters they read and write; the
# graphs of one model share a memory pool (they never run at the same time).
_CAPTURED: "weakref.WeakKeyDictionary[DynamicsModel, dict]" = weakref.WeakKeyDictionary()
_POOLS: "weakref.WeakKeyDictionary[DynamicsModel, tuple]" = weakref.WeakKeyDictionary()


def _advance(model: DynamicsModel, v: _Views, plan: StepPlan | None = None) -> None:
    """The step on torch views of the states (no grad, on the current torch stream)."""
    x = v.positions
    next_x, next_q = model(x, xyzw_to_wxyz(v.rotations_xyzw), v.object_ids, v.offsets, plan=plan)
    v.out_positions[0].copy_(x[1])  # safe in place: each row is read before it is overwritten
    v.out_positions[1].copy_(x[2])
    v.out_positions[2].copy_(next_x)
    v.out_rotations_xyzw.copy_(wxyz_to_xyzw(next_q))
    if v.out_object_ids is not None:
        v.out_object_ids.copy_(v.object_ids)


def _graph_key(model: DynamicsModel, state_in: State, state_out: State) -> tuple:
    arrays = [state_in.positions, state_in.rotations, state_in.object_ids, state_in.offsets,
              state_out.positions, state_out.rotations, state_out.object_ids]
    return (tuple(None if a is None else (a.ptr, a.shape) for a in arrays),
            tuple(t.data_ptr() for t in [*model.parameters(), *model.buffers()]))


def _check_flags(entry: _CapturedStep) -> bool:
    """Read the plan's flags (one host read); False where the capture must be made afresh."""
    flags = int(entry.plan.flags)
    entry.plan.flags.zero_()
    problems = entry.plan.problems(flags)
    if flags & ~StepPlan.FLAG_OVERFLOW:
        raise ValueError(f"state_in: within the last {GRAPH_CHECK_STEPS} captured steps: {'; '.join(problems)}")
    if flags:
        warnings.warn(f"warpgs.step: {problems[0]} within the last {GRAPH_CHECK_STEPS} captured steps (their "
                      f"coarse levels dropped the extra clusters); capturing again with room for more", stacklevel=3)
        return False
    return True


def _captured_step(model: DynamicsModel, state_in: State, state_out: State) -> None:
    graphs = _CAPTURED.setdefault(model, {})
    key = _graph_key(model, state_in, state_out)
    entry = graphs.get(key)
    if entry is not None and entry.replays % GRAPH_CHECK_STEPS == 0 and entry.replays and not _check_flags(entry):
        del graphs[key]
        entry = None
    if entry is not None:
        entry.graph.replay()
        entry.replays += 1
        return
    # First call for these arrays: plan (checking the inputs), run the planned step once
    # eagerly (it loads every kernel, which a capture cannot; its result is this call's),
    # then capture it on a side stream for the calls to come.
    views = _Views.of(state_in, state_out)
    plan = model.plan(views.positions, xyzw_to_wxyz(views.rotations_xyzw), views.object_ids, views.offsets)
    current = torch.cuda.current_stream(views.positions.device)
    side = torch.cuda.Stream(device=views.positions.device)
    side.wait_stream(current)
    graph = torch.cuda.CUDAGraph()
    if model not in _POOLS:
        _POOLS[model] = torch.cuda.graph_pool_handle()
    # Warp's current stream is the capture stream throughout, so no launch inside waits on a
    # stream outside the capture.
    with torch.cuda.stream(side), wp.ScopedStream(wp.stream_from_torch(side)):
        _advance(model, views, plan)
        with torch.cuda.graph(graph, pool=_POOLS[model], stream=side):
            _advance(model, views, plan)
    current.wait_stream(side)
    while len(graphs) >= GRAPH_CACHE_SIZE:
        del graphs[next(iter(graphs))]
    graphs[key] = _CapturedStep(graph, plan)


def step(model: DynamicsModel, state_in: State, state_out: State, graph: bool = False) -> State:
    """Advance ``state_in`` by one frame into ``state_out`` (which may be ``state_in``); returns ``state_out``.

    Runs on the model's device, ordered on Warp's current stream of that device. Without an
    active ``wp.Tape`` it runs without gradients. Inside one, the step is recorded: after
    ``tape.backward()`` the ``.grad`` of ``state_in``'s positions and rotations (where created
    with ``requires_grad=True``) and of the model's torch parameters hold the gradient. On a
    tape give every step its own ``state_out`` (with ``requires_grad=True``), as differentiable
    Warp simulations do: reusing a state would overwrite what the backward pass reads.

    ``graph=True`` (CUDA, no tape) captures the step in a CUDA graph the first time it sees
    these two states (and these parameter tensors) and replays the graph afterwards; a
    simulation that swaps two states keeps two graphs (at most ``GRAPH_CACHE_SIZE`` per model:
    new states every step would capture every step). The capture fixes what the eager step
    reads back each time (:meth:`DynamicsModel.plan`): the object count, the knn stages, and
    room for twice the coarse voxel clusters of the first state. Replays check nothing on the
    host: every ``GRAPH_CHECK_STEPS`` replays one read of the plan's flags raises a
    ``ValueError`` for ids outside the planned range, NaNs or far-away positions seen since
    the last read, and where a coarse level overflowed (its extra clusters were dropped
    meanwhile), warns and captures again with room for the new counts. Change a parameter in
    place (an optimiser step, ``load_state_dict``) and replays use it; new parameter tensors
    (``.to()``) capture again.
    """
    if not isinstance(model, DynamicsModel):
        raise TypeError(f"model: expected warpgs.DynamicsModel, got {type(model).__name__}")
    if not isinstance(graph, bool):
        raise TypeError(f"graph: expected a bool, got {type(graph).__name__}")
    param = next(model.parameters())
    device = warp_device(param.device)
    _check_state("state_in", state_in, device)
    _check_state("state_out", state_out, device)
    if state_out.num_gaussians != state_in.num_gaussians:
        raise ValueError(f"state_out: holds {state_out.num_gaussians} Gaussians, state_in {state_in.num_gaussians}")
    if active_tape() is not None:
        if graph:
            raise ValueError("graph: a captured step records nothing on the active wp.Tape; pass graph=False")
        return _step_on_tape(model, state_in, state_out)
    if graph and not device.is_cuda:
        raise ValueError(f"graph: CUDA graphs need a model on a CUDA device, this one is on {device}")
    with torch.no_grad(), torch_on_warp_stream(device):
        if graph:
            _captured_step(model, state_in, state_out)
        else:
            _advance(model, _Views.of(state_in, state_out))
    return state_out
