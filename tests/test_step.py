"""warpgs.step on Warp arrays: same result as the torch model, in place, per device."""

import pytest
import torch
import warp as wp
from conftest import DEVICES
from test_model import touching_objects

import warpgs as wg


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
