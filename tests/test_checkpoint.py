"""Model files whose stored config asks for more than the limits or than their weights: refused unallocated."""

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import warpgs as wg
from warpgs.formats.checkpoint import MAX_MODEL_LAYERS, MAX_MODEL_WIDTH
from warpgs.model.networks import NETWORKS

SMALL = dict(widths=[8, 16, 16], k=8)


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """A small model's file, as a dict (config and weights)."""
    path = tmp_path_factory.mktemp("model") / "model.pt"
    wg.DynamicsModel(wg.ModelConfig(**SMALL)).save(path)
    return torch.load(path, weights_only=True)


@pytest.fixture
def built_on(monkeypatch):
    """The devices networks are built on: only the meta device (which allocates nothing) for a refused file."""
    real, devices = NETWORKS["warpgs"], []

    def network(*args, **kwargs):
        devices.append(torch.empty(()).device.type)
        return real(*args, **kwargs)

    monkeypatch.setitem(NETWORKS, "warpgs", network)
    return devices


def _edited(tmp_path, stored, **config):
    path = tmp_path / "model.pt"
    torch.save({"config": {**stored["config"], **config}, "state_dict": stored["state_dict"]}, path)
    return path


@pytest.mark.parametrize("field, value, message", [
    ("widths", [10**6, 10**6, 10**6],
     rf"config field 'widths' asks for 1000000, over MAX_MODEL_WIDTH = {MAX_MODEL_WIDTH}"),
    ("c_mid", 10**5, r"config field 'c_mid' asks for 100000, over MAX_MODEL_WIDTH"),
    ("kernel_hidden", [8] * 1000,
     rf"config field 'kernel_hidden' asks for 1000 hidden layers, over MAX_MODEL_LAYERS = {MAX_MODEL_LAYERS}"),
    ("head_hidden", [2**40], r"config field 'head_hidden' asks for 1099511627776, over MAX_MODEL_WIDTH"),
    ("widths", [4000, 4000, 4000], r"weight '.*' is \(.*\) in the file, its config's model has \(.*4000.*\)"),
])
def test_huge_configs_are_refused_before_building(tmp_path, stored, built_on, field, value, message):
    """The issue's 1.7 KB model.pt whose config asks for > 4.8 GB of weights, and its relatives."""
    path = _edited(tmp_path, stored, **{field: value})
    with pytest.raises(ValueError, match=rf"model.pt: {message}"):
        wg.DynamicsModel.load(path)
    assert set(built_on) <= {"meta"}


def test_a_tiny_file_cannot_ask_for_a_large_model(tmp_path, stored, built_on):
    """Widths within the limits and no weights at all: a 1.7 KB file, refused from the shapes alone."""
    path = tmp_path / "model.pt"
    torch.save({"config": {**stored["config"], "widths": [MAX_MODEL_WIDTH] * 3}, "state_dict": {}}, path)
    assert path.stat().st_size < 2500
    with pytest.raises(ValueError, match=r"model.pt: its weights do not match its config's model \(missing \["):
        wg.DynamicsModel.load(path)
    assert set(built_on) <= {"meta"}


def test_baseline_configs_are_held_to_the_limits(tmp_path):
    path = tmp_path / "model.pt"
    wg.DynamicsModel(wg.ModelConfig(architecture="gs_dynamics", gs_dynamics={"hidden": 8, "steps": 1})).save(path)
    ckpt = torch.load(path, weights_only=True)
    for edit, message in [({"hidden": 10**7},
                           r"config field 'gs_dynamics.hidden' asks for 10000000, over MAX_MODEL_WIDTH"),
                          ({"steps": 10**6},
                           r"config field 'gs_dynamics.steps' asks for 1000000, over MAX_MODEL_LAYERS"),
                          ({"steps": 2}, r"its weights do not match its config's model \(missing \['net.message.1")]:
        torch.save({"config": {**ckpt["config"], "gs_dynamics": {**ckpt["config"]["gs_dynamics"], **edit}},
                    "state_dict": ckpt["state_dict"]}, path)
        with pytest.raises(ValueError, match=rf"model.pt: {message}"):
            wg.DynamicsModel.load(path)


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(widths=st.lists(st.one_of(st.sampled_from([8, 16]), st.integers(1, 2**40)), min_size=3, max_size=3),
       c_mid=st.one_of(st.just(4), st.integers(1, 2**20)),
       kernel_hidden=st.lists(st.one_of(st.just(16), st.integers(1, 2**20)), min_size=1, max_size=40))
def test_any_sizes_load_only_with_the_weights_they_describe(tmp_path_factory, stored, built_on, widths, c_mid,
                                                            kernel_hidden):
    path = _edited(tmp_path_factory.mktemp("fuzz"), stored, widths=widths, c_mid=c_mid, kernel_hidden=kernel_hidden)
    matches = widths == SMALL["widths"] and c_mid == 4 and kernel_hidden == [16]
    built_on.clear()
    try:
        model = wg.DynamicsModel.load(path)
    except ValueError as e:
        assert not matches and "model.pt" in str(e) and set(built_on) <= {"meta"}
    else:
        assert matches and model.config.widths == tuple(SMALL["widths"])
