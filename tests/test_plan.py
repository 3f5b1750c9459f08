"""Fixed-shape steps (DynamicsModel.plan): padded voxel levels, device-side flags, and the
capacity form of voxel_clusters they rest on."""

import dataclasses
import importlib

import pytest
import torch
from conftest import DEVICES
from test_model import touching_objects

import warpgs as wg
from warpgs.core import ops
from warpgs.model.plan import StepPlan

step_module = importlib.import_module("warpgs.model.step")  # the package's `step` attribute is the function


def _packed(device):
    pa, qa, ia = touching_objects(150, seed=1)
    pb, qb, ib = touching_objects(90, seed=2, offset=(0.01, -0.02))
    return (torch.cat([pa, pb], 1).to(device), torch.cat([qa, qb]).to(device), torch.cat([ia, ib]).to(device),
            torch.tensor([0, 450, 720], device=device))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("variant", ["hard", "soft", "packed", "not_object_centric", "rotation_head", "paper_packed"])
def test_planned_step_equals_the_eager_step(device, variant):
    torch.manual_seed(0)
    config = {"not_object_centric": wg.ModelConfig(object_centric=False),
              "rotation_head": wg.ModelConfig(pose_fitting=False),
              "paper_packed": wg.ModelConfig.paper()}.get(variant, wg.ModelConfig())
    model = wg.DynamicsModel(config).eval().to(device)
    positions, quats, ids = [t.to(device) for t in touching_objects(120)]
    offsets = None
    if variant in ("packed", "paper_packed"):
        positions, quats, ids, offsets = _packed(device)
    if variant == "soft":
        ids = torch.softmax(torch.randn(len(ids), 3, device=device) * 3, 1)
    with torch.no_grad():
        x, q = model(positions, quats, ids, offsets)
        plan = model.plan(positions, quats, ids, offsets)
        # Padding rows beyond every level's clusters: the real rows' results are unchanged.
        assert all(cap > 0 for cap in plan.capacities)
        px, pq = model(positions, quats, ids, offsets, plan=plan)
    assert int(plan.flags) == 0
    assert torch.allclose(px, x, atol=1e-5) and torch.allclose(pq, q, atol=1e-5)


def test_plan_capacities_hold_the_clusters_with_room():
    model = wg.DynamicsModel().eval()
    positions, quats, ids = touching_objects(200)
    plan = model.plan(positions, quats, ids)
    h = wg.model.hierarchy.build_hierarchy(positions[2], torch.eye(3)[ids], torch.tensor([0, 600]), model.config)
    for count, cap in zip(h.counts, plan.capacities):
        assert min(2 * count, 600) <= cap <= max(2 * count, count + 64)
    assert plan.num_objects == 3 and set(plan.knn_stages) == set(wg.model.hierarchy.PAIRS)


def test_planned_step_flags_what_the_eager_step_refuses():
    model = wg.DynamicsModel().eval()
    positions, quats, ids = touching_objects(60)
    plan = model.plan(positions, quats, ids)
    with torch.no_grad():
        small = dataclasses.replace(plan, capacities=(4, 2), flags=torch.zeros((), dtype=torch.int32))
        x, _ = model(positions, quats, ids, plan=small)  # overflow: extra clusters dropped, no crash
        assert int(small.flags) == StepPlan.FLAG_OVERFLOW and bool(torch.isfinite(x).all())
        model(positions, quats, torch.where(ids == 2, 7, ids), plan=plan)
        assert int(plan.flags) == StepPlan.FLAG_BAD_IDS
        plan.flags.zero_()
        bad = positions.clone()
        bad[0, 5, 1] = float("nan")
        model(bad, quats, ids, plan=plan)
        assert int(plan.flags) & StepPlan.FLAG_NON_FINITE
        plan.flags.zero_()
        model(positions + torch.tensor([1000.0, 0, 0]), quats, ids, plan=plan)
        assert int(plan.flags) == StepPlan.FLAG_OUT_OF_GRID
    assert "overflowed" in plan.problems(StepPlan.FLAG_OVERFLOW)[0]
    assert len(plan.problems(15)) == 4


def test_plan_refuses_what_it_cannot_fix():
    positions, quats, ids = touching_objects(20)
    gs = wg.DynamicsModel(wg.ModelConfig(architecture="gs_dynamics"))
    with pytest.raises(ValueError, match="plan: fixed-shape steps need architecture 'warpgs'"):
        gs.plan(positions, quats, ids)
    model = wg.DynamicsModel().eval()
    plan = model.plan(positions, quats, ids)
    with pytest.raises(ValueError, match=r"plan: made for 1 scenes, got 2 scenes"):
        model(positions, quats, ids, torch.tensor([0, 30, 60]), plan=plan)
    with pytest.raises(ValueError, match=r"object_ids: the plan expects \(60, 3\) float soft ids"):
        model(positions, quats, torch.rand(60, 4), plan=plan)
    with pytest.raises(ValueError, match="positions: the scene is empty"):
        model.plan(positions[:, :0], quats[:0], ids[:0])


@pytest.mark.parametrize("device", DEVICES)
def test_voxel_clusters_with_capacity(device):
    gen = torch.Generator().manual_seed(3)
    points = (torch.rand(300, 3, generator=gen) * 0.3).to(device)
    groups = torch.randint(0, 3, (300,), generator=gen).to(device)
    cluster, count = ops.voxel_clusters(points, 0.05, groups)
    ample, num = ops.voxel_clusters(points, 0.05, groups, capacity=count + 10)
    assert torch.equal(ample, cluster) and num.device == points.device and int(num) == count
    # Group -1 joins no cluster; the others keep their (group, cell) order.
    excluded = groups.clone()
    excluded[:50] = -1
    got, num = ops.voxel_clusters(points, 0.05, excluded, capacity=count + 10)
    assert bool((got[:50] == count + 10).all())
    want, want_num = ops.voxel_clusters(points[50:], 0.05, groups[50:])
    assert int(num) == want_num and torch.equal(got[50:], want)
    # Past the capacity: the last clusters go to row `capacity`, the count tells the true number.
    tight, num = ops.voxel_clusters(points, 0.05, groups, capacity=count // 2)
    assert int(num) == count
    assert torch.equal(tight, cluster.clamp_max(count // 2))
    with pytest.raises(ValueError, match="capacity: expected None or an int >= 1"):
        ops.voxel_clusters(points, 0.05, groups, capacity=0)
    with pytest.raises(ValueError, match=r"groups: expected values in \[0, "):
        ops.voxel_clusters(points, 0.05, excluded)


class _NoHostTraffic(torch.utils._python_dispatch.TorchDispatchMode):
    """Fails on the ops that copy a value to the host (.item(), int(), bool() of a tensor) or
    make a tensor from host data (torch.tensor): neither can run inside a CUDA graph capture."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket in (torch.ops.aten._local_scalar_dense, torch.ops.aten.lift_fresh):
            raise AssertionError(f"host traffic in a planned step: {func}")
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("variant", ["hard", "packed", "rotation_head", "paper"])
def test_planned_step_reads_nothing_back(variant):
    torch.manual_seed(0)
    config = wg.ModelConfig.paper() if variant == "paper" else wg.ModelConfig(pose_fitting=variant != "rotation_head")
    model = wg.DynamicsModel(config).eval()
    positions, quats, ids = touching_objects(60)
    offsets = None
    if variant == "packed":
        positions, quats, ids, offsets = _packed("cpu")
    plan = model.plan(positions, quats, ids, offsets)
    state = wg.State.from_torch(positions, quats, ids, offsets)
    views = step_module._Views.of(state, state.zeros_like())  # outside: on the CPU a wrap looks like host data
    with torch.no_grad(), _NoHostTraffic():
        model(positions, quats, ids, offsets, plan=plan)
        step_module._advance(model, views, plan)  # what a capture records
    with pytest.raises(AssertionError, match="host traffic"), torch.no_grad(), _NoHostTraffic():
        model(positions, quats, ids, offsets)  # the eager step does read back (its checks)
