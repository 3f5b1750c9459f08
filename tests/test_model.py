"""The dynamics model: shapes, equivariances, rigidity, masking, soft/hard IDs, gradients, checkpoints."""

import pytest
import torch

import warpgs as wg
from warpgs.kernels.reference import quat_to_matrix  # the torch twin's, independent of the maths it checks
from warpgs.model.hierarchy import build_hierarchy
from warpgs.model.layers import PointConv
from warpgs.model.rotations import matrix_to_quat, quat_multiply, rotation_6d_to_matrix


def touching_objects(n_per=200, seed=0, offset=(0.0, 0.0)):
    """Three 5 cm cubes of points; the first two touch, so relational neighbourhoods are not empty."""
    gen = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[0.0, 0.0, 0.03], [0.05, 0.0, 0.03], [0.0, 0.12, 0.03]]) + torch.tensor([*offset, 0.0])
    ids = torch.arange(3).repeat_interleave(n_per)
    x = centres[ids] + (torch.rand(3 * n_per, 3, generator=gen) - 0.5) * 0.05
    v = (torch.randn(3, 3, generator=gen) * 0.004)[ids]
    positions = torch.stack([x - 2 * v, x - v, x])
    quats = torch.nn.functional.normalize(torch.randn(3 * n_per, 4, generator=gen), dim=1)
    return positions, quats, ids


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return wg.DynamicsModel().eval()


def test_packed_batches_of_different_sizes(model):
    pa, qa, ia = touching_objects(150, seed=1)
    pb, qb, ib = touching_objects(90, seed=2)
    positions = torch.cat([pa, pb], dim=1)
    quats, ids = torch.cat([qa, qb]), torch.cat([ia, ib])
    offsets = torch.tensor([0, 450, 720])
    with torch.no_grad():
        x, q = model(positions, quats, ids, offsets)
        xa, qa_ = model(pa, qa, ia)
    assert x.shape == (720, 3) and q.shape == (720, 4)
    assert torch.allclose(q.norm(dim=1), torch.ones(720), atol=1e-5)
    # Packing does not change a scene's prediction.
    assert torch.allclose(x[:450], xa, atol=1e-5) and torch.allclose(q[:450], qa_, atol=1e-5)


def test_translation_and_permutation_equivariance(model):
    positions, quats, ids = touching_objects()
    with torch.no_grad():
        x, q = model(positions, quats, ids)
        shift = torch.tensor([0.1, -0.2, 0.0])  # a multiple of the shared 2 cm / 5 cm lattice
        xs, qs = model(positions + shift, quats, ids)
        perm = torch.randperm(len(ids), generator=torch.Generator().manual_seed(3))
        xp, qp = model(positions[:, perm], quats[perm], ids[perm])
    assert torch.allclose(xs - shift, x, atol=1e-5) and torch.allclose(qs, q, atol=1e-5)
    assert torch.allclose(xp, x[perm], atol=1e-5) and torch.allclose(qp, q[perm], atol=1e-5)


def test_pose_fitting_moves_every_object_rigidly(model):
    positions, quats, ids = touching_objects()
    with torch.no_grad():
        x, q = model(positions, quats, ids)
    for obj in range(3):
        sel = ids == obj
        pairwise = lambda p: (p.double()[:, None] - p.double()[None]).norm(dim=-1)  # noqa: E731
        before, after = pairwise(positions[2, sel]), pairwise(x[sel])
        assert (before - after).abs().max() <= 1e-5
        # The Gaussians' rotations turn by the object's rotation: relative rotations are kept.
        R_before, R_after = quat_to_matrix(quats[sel]), quat_to_matrix(q[sel])
        rel_before = R_before[0].T @ R_before[1]
        rel_after = R_after[0].T @ R_after[1]
        assert torch.allclose(rel_before, rel_after, atol=1e-5)


def test_object_conv_ignores_other_objects_and_relational_its_own():
    positions, _, ids = touching_objects()
    cfg = wg.ModelConfig()
    ids_vec = torch.nn.functional.one_hot(ids, 3).float()
    h = build_hierarchy(positions[2], ids_vec, torch.tensor([0, len(ids)]), cfg)
    nb = h.neighbours[(0, 0)]
    assert bool(((nb.same_object < 1) & (nb.idx >= 0)).any()), "the scene must have cross-object neighbours"
    torch.manual_seed(0)
    obj_conv, rel_conv = PointConv(5, 7, 4, (8,), "object"), PointConv(5, 7, 4, (8,), "relational")
    x = torch.randn(len(ids), 5)
    x_other = x.clone()
    x_other[ids != 0] = torch.randn(int((ids != 0).sum()), 5)  # change every point not of object 0
    x_own = x.clone()
    x_own[ids == 0] = torch.randn(int((ids == 0).sum()), 5)  # change object 0's points
    sel = ids == 0
    with torch.no_grad():
        assert torch.allclose(obj_conv(x, nb)[sel], obj_conv(x_other, nb)[sel], atol=1e-6)
        assert not torch.allclose(obj_conv(x, nb)[sel], obj_conv(x_own, nb)[sel], atol=1e-3)
        assert torch.allclose(rel_conv(x, nb)[sel], rel_conv(x_own, nb)[sel], atol=1e-6)
        assert not torch.allclose(rel_conv(x, nb)[sel], rel_conv(x_other, nb)[sel], atol=1e-3)


def test_one_hot_soft_ids_equal_hard_ids(model):
    positions, quats, ids = touching_objects()
    with torch.no_grad():
        x, q = model(positions, quats, ids)
        xs, qs = model(positions, quats, torch.nn.functional.one_hot(ids, 3).float())
    assert torch.allclose(x, xs, atol=1e-6) and torch.allclose(q, qs, atol=1e-6)


@pytest.mark.parametrize("cfg", [wg.ModelConfig(), wg.ModelConfig(object_centric=False),
                                 wg.ModelConfig(pose_fitting=False, parameterisation="acceleration"),
                                 wg.ModelConfig.paper(), wg.ModelConfig.paper(pose_fitting=False)])
def test_gradients_reach_every_parameter(cfg):
    torch.manual_seed(0)
    model = wg.DynamicsModel(cfg)
    positions, quats, ids = touching_objects(seed=4)
    soft = torch.softmax(4 * torch.nn.functional.one_hot(ids, 3).float() + torch.rand(len(ids), 3), 1)
    x, q = model(positions, quats, soft)
    target = positions[2] + 0.01
    loss = torch.nn.functional.huber_loss(x, target, delta=0.05) + (1 - q[:, 0]).mean()
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing, f"no gradient reaches {missing}"
    assert model.net.rotation_head == (not model.config.pose_fitting)


def test_rollout_and_checkpoint_round_trip(tmp_path, model):
    positions, quats, ids = touching_objects(80)
    with torch.no_grad():
        xs, qs = wg.rollout(model, positions, quats, ids, steps=3)
    assert xs.shape == (3, 240, 3) and qs.shape == (3, 240, 4)
    model.save(tmp_path / "m.pt")
    again = wg.DynamicsModel.load(tmp_path / "m.pt").eval()
    with torch.no_grad():
        assert torch.equal(again(positions, quats, ids)[0], model(positions, quats, ids)[0])
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt: not a readable warpgs checkpoint"):
        wg.DynamicsModel.load(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="steps"):
        wg.rollout(model, positions, quats, ids, steps=0)


def test_a_rollout_that_leaves_the_scene_raises_with_its_predictions_so_far():
    from warpgs.model import ROLLOUT_BOUND_M, ModelConfig, RolloutDiverged

    positions, quats, ids = touching_objects(40)
    positions = positions + torch.tensor([30.0, 0.0, 0.0]) * torch.arange(3.0)[:, None, None]  # 30 m a frame
    model = wg.DynamicsModel(ModelConfig(prior="ballistic")).eval()  # untrained: its prior, the motion goes on
    with torch.no_grad(), pytest.raises(RolloutDiverged, match="prediction of step 2 of 5 reaches") as caught:
        wg.rollout(model, positions, quats, ids, steps=5)
    e = caught.value
    assert e.step == 1 and e.positions.shape == (2, 120, 3) and e.quats.shape == (2, 120, 4)
    assert e.extent > ROLLOUT_BOUND_M >= float(e.positions[0].abs().max())
    xs, qs = e.padded()
    assert xs.shape == (5, 120, 3) and qs.shape == (5, 120, 4) and torch.equal(xs[4], e.positions[1])

    # A non-finite prediction is held at the frame before it (at step 1: the last input frame).
    start, start_q = positions[:, :5], quats[:5]

    def nan_from(first_nan):
        calls = []

        def step(x, q, ids, offsets):
            calls.append(1)
            return (x[2] + 0.01 if len(calls) <= first_nan else torch.full_like(x[2], float("nan"))), q
        return step

    for first_nan, held in ((1, lambda e: start[2] + 0.01), (0, lambda e: start[2])):
        with pytest.raises(RolloutDiverged, match=f"prediction of step {first_nan + 1} of 4 is not finite") as caught:
            wg.rollout(nan_from(first_nan), start, start_q, ids[:5], steps=4)
        e = caught.value
        assert e.extent is None and e.positions.shape == (first_nan + 1, 5, 3)
        assert torch.equal(e.positions[-1], held(e)) and torch.equal(e.quats[-1], start_q)
        assert all(bool(torch.isfinite(t).all()) for t in e.padded())

    # Finite positions with a non-finite rotation diverge too (the rotations turn the Gaussians drawn).
    def nan_rotations(x, q, ids, offsets):
        return x[2] + 0.01, torch.full_like(q, float("nan"))

    with pytest.raises(RolloutDiverged, match="prediction of step 1 of 4 is not finite") as caught:
        wg.rollout(nan_rotations, start, start_q, ids[:5], steps=4)
    assert torch.equal(caught.value.quats[-1], start_q) and torch.equal(caught.value.positions[-1], start[2])


def test_rotation_helpers():
    gen = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(100, 4, generator=gen), dim=1)
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    assert torch.allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-5)
    # Every branch: half-turns about x, y, z and near them, where w ~ 0 and one of x, y, z leads.
    turns = torch.nn.functional.normalize(torch.tensor(
        [[0.0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1e-3, 0.2, 1, 0], [1e-4, 0, -0.1, 1], [1, 1e-3, 0, 0]]), dim=1)
    assert torch.allclose(matrix_to_quat(quat_to_matrix(turns)), turns, atol=1e-5)
    # The Hamilton product composes rotations (b first), and broadcasts.
    a, b = q[:50], q[50:]
    assert torch.allclose(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-5)
    assert torch.allclose(quat_multiply(a[:1], b), quat_multiply(a[:1].expand(50, 4), b))
    R = rotation_6d_to_matrix(torch.randn(50, 6, generator=gen))
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(50, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(50), atol=1e-5)


@pytest.mark.parametrize("kwargs,match", [
    (dict(parameterisation="jerk"), "parameterisation"), (dict(k=0), "k: expected"), (dict(k=33), "k: at most 32"),
    (dict(widths=(32, 64)), "widths"), (dict(voxel_sizes=(0.05, 0.02)), "voxel_sizes"),
    (dict(radii=(0.1, -1, 0.2)), "radii"),
])
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        wg.ModelConfig(**kwargs)
    with pytest.raises(ValueError, match="unknown ModelConfig fields"):
        wg.ModelConfig.from_dict({"depth": 3})
    assert wg.ModelConfig.from_dict(wg.ModelConfig().to_dict()) == wg.ModelConfig()
    assert not wg.ModelConfig(object_centric=False).pose_fitting


def test_gs_dynamics_config_bounds_the_skinning_neighbours():
    from warpgs.model.networks.gs_dynamics import GSDynamicsConfig
    with pytest.raises(ValueError, match="skin_k: at most 32"):
        GSDynamicsConfig(skin_k=33)
    assert GSDynamicsConfig(skin_k=32).skin_k == 32


def test_bad_model_inputs(model):
    positions, quats, ids = touching_objects(20)
    with pytest.raises(ValueError, match="positions: expected shape"):
        model(positions[:2], quats, ids)
    with pytest.raises(ValueError, match="quats: expected shape"):
        model(positions, quats[:5], ids)
    with pytest.raises(TypeError, match="object_ids: hard ids must be int64"):
        model(positions, quats, ids.int())
    with pytest.raises(ValueError, match="positions: contains NaN"):
        model(positions * float("nan"), quats, ids)


def test_knn_plans_are_kept_across_steps_and_never_change_the_result():
    from warpgs.model.hierarchy import PAIRS
    from warpgs.model.networks.object_centric import KNN_REPLAN_STEPS

    torch.manual_seed(0)
    model = wg.DynamicsModel().eval()
    positions, quats, ids = touching_objects(60)
    with torch.no_grad():
        planned = model(positions, quats, ids)
        assert set(model.net._knn_stages) == set(PAIRS)  # one plan per (query, source) level pair
        first = dict(model.net._knn_stages)
        for stages in (1, 4):  # any plan, same neighbours
            model.net._knn_stages.update({pair: stages for pair in PAIRS})
            again = model(positions, quats, ids)
            assert model.net._knn_stages == {pair: stages for pair in PAIRS}  # reused, not re-planned
            assert torch.equal(again[0], planned[0]) and torch.equal(again[1], planned[1])
        model.net._knn_plan_steps = KNN_REPLAN_STEPS  # the plan's time is up: made afresh
        model(positions, quats, ids)
    assert model.net._knn_stages == first


def test_a_network_registered_here_is_built_and_run_by_the_model(tmp_path):
    from warpgs.model.networks import NETWORKS, DynamicsNetwork, register_network

    class ScaledVelocity(DynamicsNetwork):
        """Moves every Gaussian on by its last velocity times one learned gain, without rotating it."""

        def __init__(self, config):
            super().__init__()
            self.gain = torch.nn.Parameter(torch.full((), 0.5))

        def forward(self, positions, object_ids, membership, offsets, plan=None):
            rotation = torch.eye(3, dtype=positions.dtype).expand(positions.shape[1], 3, 3)
            return positions[2] + self.gain * (positions[2] - positions[1]), rotation

    with pytest.raises(ValueError, match="architecture: expected one of"):
        wg.ModelConfig(architecture="scaled_velocity")
    register_network("scaled_velocity")(ScaledVelocity)
    try:
        with pytest.raises(ValueError, match="already names ScaledVelocity"):
            register_network("scaled_velocity")(ScaledVelocity)
        model = wg.DynamicsModel(wg.ModelConfig(architecture="scaled_velocity"))
        assert isinstance(model.net, ScaledVelocity) and list(model.state_dict()) == ["net.gain"]
        positions, quats, ids = touching_objects(20)
        x, q = model(positions, quats, ids)
        assert torch.allclose(x, positions[2] + 0.5 * (positions[2] - positions[1]))
        assert torch.allclose(q, quats / quats.norm(dim=1, keepdim=True))
        with pytest.raises(ValueError, match="plan: fixed-shape steps need architecture 'warpgs', not 'scaled_vel"):
            model.plan(positions, quats, ids)
        model.save(tmp_path / "model.pt")
        assert isinstance(wg.DynamicsModel.load(tmp_path / "model.pt").net, ScaledVelocity)
    finally:
        del NETWORKS["scaled_velocity"]


def test_hierarchy_sorts_each_level_once_for_the_searches_that_read_it_alike(monkeypatch):
    """The paper preset's searches share a radius, so those of one source level in the same stages
    share one knn_grid; their lists equal those of searches that each sort for themselves."""
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(3000, 3, generator=gen) * torch.tensor([0.3, 0.3, 0.05])
    ids = torch.eye(3)[torch.randint(0, 3, (3000,), generator=gen)]
    offsets = torch.tensor([0, 3000])
    cfg = wg.ModelConfig.paper()
    built = []
    knn_grid = wg.ops.knn_grid
    monkeypatch.setattr(wg.ops, "knn_grid", lambda *a, **kw: built.append(a[1:3]) or knn_grid(*a, **kw))
    stages = {}
    shared = build_hierarchy(x, ids, offsets, cfg, stages)
    assert len(built) == len({(s, stages[(q, s)]) for q, s in stages}) < len(stages)
    alone = build_hierarchy(x, ids, offsets, cfg)  # no stages given: every search plans and sorts itself
    for pair, n in shared.neighbours.items():
        assert torch.equal(n.idx, alone.neighbours[pair].idx), pair
