"""warpgs.step on Warp arrays: same result as the torch model, in place, per device."""

import importlib

import pytest
import torch
import warp as wp
from conftest import DEVICES
from test_model import touching_objects

import warpgs as wg
from warpgs.utils.checks import MAX_OBJECTS

step_module = importlib.import_module("warpgs.model.step")  # the package's `step` attribute is the function


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return wg.DynamicsModel().eval()


@pytest.mark.parametrize("device", DEVICES)
def test_step_matches_the_model_and_shifts_history(model, device):
    model = model.to(device)
    positions, quats, ids = [t.to(device) for t in touching_objects(60)]
    state = wg.State.from_torch(positions, quats, ids)
    out = state.zeros_like()
    wg.step(model, state, out)
    with torch.no_grad():
        x, q = model(positions, quats, ids)
    got = wp.to_torch(out.positions)
    assert torch.allclose(got[2], x, atol=1e-6)
    assert torch.equal(got[0], positions[1]) and torch.equal(got[1], positions[2])
    assert torch.allclose(wp.to_torch(out.rotations), q[:, [1, 2, 3, 0]], atol=1e-6)  # Warp's x, y, z, w
    # In place: the same state as input and output, and a second step from there.
    wg.step(model, state, state)
    assert torch.allclose(wp.to_torch(state.positions), got, atol=1e-6)
    wg.step(model, state, out)
    assert bool(torch.isfinite(wp.to_torch(out.positions)).all())
    model.to("cpu")


def test_state_from_gaussians_at_rest(model):
    positions, quats, ids = touching_objects(40)
    g = wg.Gaussians(positions[2], quats, torch.full((120, 3), -5.0), torch.zeros(120), torch.zeros(120, 1, 3),
                     object_ids=ids)
    state = wg.State.from_gaussians(g)
    assert state.num_gaussians == 120 and state.positions.shape == (3, 120)
    assert torch.equal(wp.to_torch(state.positions)[0], positions[2])
    with pytest.raises(ValueError, match="object_ids are needed"):
        wg.State.from_gaussians(g.replace(object_ids=None))


def test_bad_states(model):
    positions, quats, ids = touching_objects(10)
    state = wg.State.from_torch(positions, quats, ids)
    small = wg.State.from_torch(positions[:, :5], quats[:5], ids[:5])
    with pytest.raises(ValueError, match="state_out: holds 5 Gaussians"):
        wg.step(model, state, small)
    with pytest.raises(TypeError, match="model: expected warpgs.DynamicsModel"):
        wg.step(torch.nn.Linear(2, 2), state, state)
    with pytest.raises(TypeError, match="state_in: expected warpgs.State"):
        wg.step(model, positions, state)


def test_graph_needs_cuda_and_no_tape(model):
    positions, quats, ids = touching_objects(10)
    state = wg.State.from_torch(positions, quats, ids)
    with pytest.raises(ValueError, match="graph: CUDA graphs need a model on a CUDA device"):
        wg.step(model, state, state.zeros_like(), graph=True)
    with pytest.raises(TypeError, match="graph: expected a bool"):
        wg.step(model, state, state.zeros_like(), graph="yes")


def _cuda_model():
    torch.manual_seed(0)
    return wg.DynamicsModel().eval().to("cuda")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_captured_steps_replay_the_eager_steps():
    model = _cuda_model()
    positions, quats, ids = [t.to("cuda") for t in touching_objects(200)]
    eager_a = wg.State.from_torch(positions, quats, ids)
    eager_b = eager_a.zeros_like()
    graph_a = wg.State.from_torch(positions, quats, ids)
    graph_b = graph_a.zeros_like()
    for _ in range(6):  # two graphs (a -> b, b -> a), each replayed
        wg.step(model, eager_a, eager_b)
        wg.step(model, graph_a, graph_b, graph=True)
        eager_a, eager_b, graph_a, graph_b = eager_b, eager_a, graph_b, graph_a
        assert torch.allclose(wp.to_torch(graph_a.positions), wp.to_torch(eager_a.positions), atol=1e-5)
        assert torch.allclose(wp.to_torch(graph_a.rotations), wp.to_torch(eager_a.rotations), atol=1e-5)
    assert len(step_module._CAPTURED[model]) == 2
    kept = []  # alive, so that no two pairs of states share memory (and so a graph)
    for _ in range(step_module.GRAPH_CACHE_SIZE + 1):  # fresh states each call: the oldest graphs go
        kept.append(wg.State.from_torch(positions, quats, ids))
        kept.append(kept[-1].zeros_like())
        wg.step(model, kept[-2], kept[-1], graph=True)
    assert len(step_module._CAPTURED[model]) == step_module.GRAPH_CACHE_SIZE
    # In place, and a parameter changed in place: the replay reads it.
    in_place, eager = wg.State.from_torch(positions, quats, ids), wg.State.from_torch(positions, quats, ids)
    for _ in range(3):
        wg.step(model, in_place, in_place, graph=True)
        wg.step(model, eager, eager)
    with torch.no_grad():
        model.net.head[2].bias.add_(0.01)
    wg.step(model, in_place, in_place, graph=True)
    wg.step(model, eager, eager)
    assert torch.allclose(wp.to_torch(in_place.positions), wp.to_torch(eager.positions), atol=1e-5)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("prior, contact_slip, friction", [("ballistic", False, 0.0), ("rigid", False, 0.0),
                                                           ("rigid", True, 0.0), ("ballistic", False, 0.25),
                                                           ("rigid", False, 0.25)])
def test_captured_steps_with_a_prior_replay_the_eager_steps(prior, contact_slip, friction):
    """The priors' work (the rigid prior's fit, both lifts, the friction's sphere fits) and the contact
    slip's read nothing back to the host, so they capture."""
    torch.manual_seed(0)
    config = wg.ModelConfig(prior=prior, contact_slip=contact_slip, prior_friction=friction)
    model = wg.DynamicsModel(config).eval().to("cuda")
    positions, quats, ids = [t.to("cuda") for t in touching_objects(200)]
    eager_a, graph_a = wg.State.from_torch(positions, quats, ids), wg.State.from_torch(positions, quats, ids)
    eager_b, graph_b = eager_a.zeros_like(), graph_a.zeros_like()
    for _ in range(4):
        wg.step(model, eager_a, eager_b)
        wg.step(model, graph_a, graph_b, graph=True)
        eager_a, eager_b, graph_a, graph_b = eager_b, eager_a, graph_b, graph_a
        assert torch.allclose(wp.to_torch(graph_a.positions), wp.to_torch(eager_a.positions), atol=1e-5)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_captured_step_reports_its_flags(monkeypatch):

    monkeypatch.setattr(step_module, "GRAPH_CHECK_STEPS", 2)
    model = _cuda_model()
    positions, quats, ids = [t.to("cuda") for t in touching_objects(100)]
    state = wg.State.from_torch(positions, quats, ids)
    out = state.zeros_like()
    wg.step(model, state, out, graph=True)  # captures
    wg.step(model, state, out, graph=True)
    wp.to_torch(state.object_ids)[:10] = 9  # outside the planned 3 objects
    wg.step(model, state, out, graph=True)
    with pytest.raises(ValueError, match=r"object ids outside \[0, 3\)"):
        wg.step(model, state, out, graph=True)
    # Spread the points apart: the coarse levels overflow, which warns and captures again.
    wp.to_torch(state.object_ids).copy_(ids)
    small = wg.State.from_torch(positions, quats, ids)
    small_out = small.zeros_like()
    wg.step(model, small, small_out, graph=True)  # planned on three 5 cm cubes
    wp.to_torch(small.positions).mul_(40.0)  # 2 m cubes: every point its own voxel
    wg.step(model, small, small_out, graph=True)
    wg.step(model, small, small_out, graph=True)
    with pytest.warns(UserWarning, match="overflowed its capacity"):
        wg.step(model, small, small_out, graph=True)
    assert bool(torch.isfinite(wp.to_torch(small_out.positions)).all())
    eager_out = small.zeros_like()
    wg.step(model, small, eager_out)
    assert torch.allclose(wp.to_torch(small_out.positions), wp.to_torch(eager_out.positions), atol=1e-5)


def test_zero_quaternions_and_huge_object_ids_are_refused(model):
    """A zero rotation would normalise to NaN; an id of 1e6 would make an (N, 1e6 + 1) membership
    (38 GB for 10k Gaussians): both refused with the limit named, in the model and in wg.step."""
    positions, quats, ids = touching_objects(10)
    zero = quats.clone()
    zero[7] = 0.0
    with pytest.raises(ValueError, match=r"quats: 1 rotation\(s\) of norm < MIN_QUAT_NORM = 1e-12 .* first at row 7"):
        model(positions, zero, ids)
    with pytest.raises(ValueError, match=r"quats: 1 rotation\(s\) of norm < MIN_QUAT_NORM"):
        wg.step(model, wg.State.from_torch(positions, zero, ids), wg.State.from_torch(positions, quats, ids))
    huge = ids.clone()
    huge[3] = 10**6
    message = rf"object_ids: id 1000000 is over the limit of MAX_OBJECTS = {MAX_OBJECTS} objects"
    with pytest.raises(ValueError, match=message):
        model(positions, quats, huge)
    with pytest.raises(ValueError, match=message):
        wg.step(model, wg.State.from_torch(positions, quats, huge), wg.State.from_torch(positions, quats, ids))
    with pytest.raises(ValueError, match=message):
        model.plan(positions, quats, huge)
    tiny = quats * 1e-6  # unnormalised but a rotation: the model normalises it
    x, q = model(positions, tiny, ids)
    assert torch.isfinite(x).all() and torch.allclose(q, model(positions, quats, ids)[1], atol=1e-5)
