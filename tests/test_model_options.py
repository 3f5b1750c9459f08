"""ModelConfig's options from the authors' released code: each changes what it claims (small, hand-checked cases)."""

import pytest
import torch
from test_model import touching_objects

import warpgs as wg
from warpgs.model.bottleneck import ObjectBottleneck, RelationalBottleneck, UpsamplingBottleneck, neighbour_max
from warpgs.model.config import ModelConfig
from warpgs.model.hierarchy import PAIRS, Neighbours, build_hierarchy
from warpgs.model.layers import InteractionBlock, masked_sum
from warpgs.model.networks.object_centric import ObjectCentricNetwork


def _hierarchy(positions, ids, config, training=False):
    return build_hierarchy(positions, ids, torch.tensor([0, len(positions)]), config, training=training)


def _linear_widths(seq):
    return [(m.in_features, m.out_features) for m in seq if isinstance(m, torch.nn.Linear)]


def test_paper_config_and_old_checkpoints():
    paper = ModelConfig.paper()
    assert paper.k == (32, 16, 8) and paper.head_hidden == (256, 256, 256) and paper.kernel_hidden == (8, 8)
    assert paper.radii == (0.15, 0.15, 0.15) and paper.block == "bottleneck"
    assert ModelConfig.paper(k=8).k == (8, 8, 8)  # overrides; an int k is the same k at every level
    # JSON-like lists come back as the typed tuples.
    as_lists = {key: list(v) if isinstance(v, tuple) else v for key, v in paper.to_dict().items()}
    assert ModelConfig.from_dict(as_lists) == paper
    # A checkpoint written before these options: today's model, its head as wide as its dense level.
    new_fields = ("block", "head_hidden", "pooling", "id_similarity", "normaliser", "isolated_relational_shortcut",
                  "rigid_fit_ids")
    old = {key: v for key, v in ModelConfig(widths=(16, 32, 64)).to_dict().items() if key not in new_fields}
    old.update(k=16, kernel_hidden=16)
    loaded = ModelConfig.from_dict(old)
    assert loaded.head_hidden == (16,) and loaded.k == (16, 16, 16) and loaded.kernel_hidden == (16,)
    assert loaded == ModelConfig(widths=(16, 32, 64), head_hidden=(16,))


@pytest.mark.parametrize("kwargs,match", [
    (dict(block="resnet"), "block: expected one of"), (dict(pooling="max"), "pooling: expected one of"),
    (dict(id_similarity="l2"), "id_similarity"), (dict(normaliser="none"), "normaliser"),
    (dict(rigid_fit_ids="vote"), "rigid_fit_ids"), (dict(isolated_relational_shortcut=1), "isolated_relational"),
    (dict(k=(32, 16)), "k: expected 3 ints"), (dict(k=(32, 16, 33)), "k: at most 32"),
    (dict(head_hidden=()), "head_hidden"), (dict(kernel_hidden=(8, 0)), "kernel_hidden"),
    (dict(block="bottleneck", widths=(2, 4, 8)), "widths: bottleneck blocks"),
])
def test_option_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig(**kwargs)


def _three_points(config):
    """Query 0 at the origin; point 1 at 1 cm, point 2 at 1.5 cm; soft ID vectors of two objects."""
    positions = torch.tensor([[0.0, 0.0, 0.01], [0.01, 0.0, 0.01], [0.0, 0.015, 0.01]])
    ids = torch.tensor([[1.0, 0.0], [0.5, 0.5], [0.6, 0.8]])
    return _hierarchy(positions, ids, config).neighbours[(0, 0)]


def test_cosine_id_mask_against_the_dot_product():
    dot = _three_points(ModelConfig(k=3))
    cosine = _three_points(ModelConfig(k=3, id_similarity="cosine"))
    assert dot.idx[0].tolist() == [0, 1, 2]
    # w_0 = (1, 0): dot products 1, 0.5, 0.6; |w_1| = 1/sqrt(2), |w_2| = 1: cosines 1, 1/sqrt(2), 0.6.
    torch.testing.assert_close(dot.same_object[0], torch.tensor([1.0, 0.5, 0.6]))
    torch.testing.assert_close(cosine.same_object[0], torch.tensor([1.0, 2 ** -0.5, 0.6]))
    # w_1 against itself: dot 0.5, cosine 1.
    assert dot.same_object[1, 0] == pytest.approx(0.5) and cosine.same_object[1, 0] == pytest.approx(1.0)


def test_paper_neighbours_end_at_15_cm():
    positions = torch.tensor([[0.0, 0.0, 0.01], [0.149, 0.0, 0.01], [0.0, 0.151, 0.01]])
    nb = _hierarchy(positions, torch.eye(3), ModelConfig.paper()).neighbours[(0, 0)]
    assert nb.idx[0].tolist()[:3] == [0, 1, -1] and nb.valid[0].sum() == 2
    assert nb.idx[2].tolist()[:2] == [2, -1]  # 0.151 m from the query, 0.212 m from point 1: alone


def test_sum_plus_one_normaliser():
    # One query, neighbours 0 and 1 (masks 1 and 0.5) and a padded slot whose mask is ignored.
    x = torch.tensor([[2.0], [4.0]])
    nb = Neighbours(idx=torch.tensor([[0, 1, -1]]), rel=torch.zeros(3, 3), same_object=torch.zeros(1, 3),
                    valid=torch.tensor([[1.0, 1.0, 0.0]]))
    m = torch.tensor([[1.0, 0.5, 0.7]])
    w = torch.ones(1, 3, 1)
    # sum m x w = 1 * 2 + 0.5 * 4 = 4, sum m = 1.5
    assert masked_sum(x, w, nb, m, plus_one=False).item() == pytest.approx(4 / 1.5)
    assert masked_sum(x, w, nb, m, plus_one=True).item() == pytest.approx(4 / 2.5)
    # Its gradient is the formula's, in x, w and m alike.
    gen = torch.Generator().manual_seed(0)
    w = torch.rand(1, 3, 2, generator=gen)
    grads = []
    for fused in (True, False):
        a, b, c = (t.clone().requires_grad_() for t in (x, w, m))
        if fused:
            out = masked_sum(a, b, nb, c, plus_one=True)
        else:
            mv = c * nb.valid
            out = torch.einsum("qk,qkc,qkj->qcj", mv, a[nb.idx.clamp_min(0)], b).flatten(1) / (mv.sum(1) + 1)
        (out * torch.tensor([[1.0, -2.0]])).sum().backward()
        grads.append([a.grad, b.grad, c.grad * nb.valid])  # a padded slot's mask gradient: any
    for fused, formula in zip(*grads):
        torch.testing.assert_close(fused, formula)


def test_k_follows_the_query_level():
    positions, _, ids = touching_objects(200)
    config = ModelConfig.paper()
    h = _hierarchy(positions[2], torch.eye(3)[ids], config)
    assert {pair: h.neighbours[pair].idx.shape[1] for pair in PAIRS} == {
        (0, 0): 32, (1, 0): 16, (1, 1): 16, (2, 1): 8, (2, 2): 8, (1, 2): 16, (0, 1): 32}
    for pair in PAIRS:
        assert h.neighbours[pair].idx.shape[0] == len(h.levels[pair[0]].positions)


@pytest.mark.parametrize("training", [False, True])
def test_random_point_pooling_keeps_one_input_point_per_voxel(training):
    positions, _, ids = touching_objects(200)
    x, onehot = positions[2], torch.eye(3)[ids]
    torch.manual_seed(0)
    h = _hierarchy(x, onehot, ModelConfig(pooling="random_point"), training)
    means = _hierarchy(x, onehot, ModelConfig())
    for fine, level, cell in zip(h.levels, h.levels[1:], (0.02, 0.05)):
        # Each coarse point is one of the finer points, with that point's IDs ...
        match = (level.positions[:, None, :] == fine.positions[None]).all(-1)
        assert bool(match.any(1).all())
        row = match.int().argmax(1)
        assert torch.equal(level.ids, fine.ids[row])
        # ... lying in the cell of the points that pool into it, one per cell of the scene (objects mixed).
        cells = torch.floor(fine.positions / cell)
        assert torch.equal(torch.floor(level.positions / cell)[level.cluster], cells)
        assert len(level.positions) == len(torch.unique(cells, dim=0))
    # The touching cubes share 2 cm cells, which the per-object means split.
    assert len(h.levels[1].positions) < len(means.levels[1].positions)
    again = _hierarchy(x, onehot, ModelConfig(pooling="random_point"), training)
    assert torch.equal(again.levels[1].positions, h.levels[1].positions) != training  # eval repeats


def _blocks_scene(config):
    positions, _, ids = touching_objects(80)
    return _hierarchy(positions[2], torch.eye(3)[ids], config)


def _silence_conv(block):
    """Zero the last BatchNorm of the conv path: the block's output is then its shortcut's."""
    bn = block.unary_out[1] if hasattr(block, "unary_out") else block.linear[1]
    torch.nn.init.zeros_(bn.weight)
    torch.nn.init.zeros_(bn.bias)


def test_bottleneck_shapes_and_shortcuts():
    config = ModelConfig.paper()
    h = _blocks_scene(config)
    nb = h.neighbours
    n0, n1 = len(h.levels[0].positions), len(h.levels[1].positions)
    torch.manual_seed(0)
    down = ObjectBottleneck(32, 64, across_levels=True, config=config).eval()
    same = ObjectBottleneck(32, 32, across_levels=False, config=config).eval()
    up = UpsamplingBottleneck(64, 32, config).eval()
    # unary in -> out / 4, the kernel MLP 3 -> 8 -> 8 -> 4, the encoding 3 -> out / 4 -> min(out / 4, 32)
    assert _linear_widths(down.unary_in[0]) == [(32, 16)]
    assert _linear_widths(down.kernel) == [(3, 8), (8, 8), (8, 4)]
    assert _linear_widths(down.position_encoding) == [(3, 16), (16, 16)]
    assert _linear_widths(down.linear) == [((16 + 16) * 4, 16)] and _linear_widths(down.unary_out) == [(16, 64)]
    assert sum(isinstance(m, torch.nn.BatchNorm1d) for m in down.kernel) == 3
    x0, x1 = torch.randn(n0, 32), torch.randn(n1, 64)
    with torch.no_grad():
        assert down(x0, nb[(1, 0)]).shape == (n1, 64)
        assert up(x1, nb[(0, 1)], torch.randn(n0, 32)).shape == (n0, 32)
        # Shortcuts: the input itself on one level, the max over the neighbours across levels.
        _silence_conv(same)
        leaky = torch.nn.functional.leaky_relu
        torch.testing.assert_close(same(x0, nb[(0, 0)]), leaky(x0, 0.2))
        wide = ObjectBottleneck(32, 32, across_levels=True, config=config).eval()
        _silence_conv(wide)
        pooled = neighbour_max(x0, nb[(1, 0)])
        torch.testing.assert_close(wide(x0, nb[(1, 0)]), leaky(pooled, 0.2))
        q = 0
        real = nb[(1, 0)].idx[q][nb[(1, 0)].idx[q] >= 0]
        torch.testing.assert_close(pooled[q], x0[real].amax(0))


def test_head_widths():
    default = wg.DynamicsModel()
    paper = wg.DynamicsModel(ModelConfig.paper())
    assert _linear_widths(default.net.head) == [(32, 32), (32, 3)]
    assert _linear_widths(paper.net.head) == [(32, 256), (256, 256), (256, 256), (256, 3)]


def _with_loner(config):
    """The three cubes and one Gaussian 1 m away from them."""
    positions, _, ids = touching_objects(60)
    x = torch.cat([positions[2], torch.tensor([[1.0, 1.0, 0.03]])])
    ids = torch.cat([ids, torch.tensor([2])])
    return _hierarchy(x, torch.eye(3)[ids], config)


@pytest.mark.parametrize("gated", [True, False])
def test_relational_conv_of_a_lone_point_passes_its_shortcut(gated):
    config = ModelConfig.paper(isolated_relational_shortcut=gated)
    nb = _with_loner(config).neighbours[(0, 0)]
    assert nb.valid[-1].sum() == 1 and bool((nb.valid[:-1].sum(1) > 1).all())
    torch.manual_seed(0)
    conv = RelationalBottleneck(32, config).eval()
    x = torch.randn(len(nb.idx), 32)
    with torch.no_grad():
        y = conv(x, nb)
    assert torch.equal(y[-1], x[-1]) == gated
    assert not torch.allclose(y[:-1], x[:-1])
    # warpgs's own block: the relational refinement is left out there.
    block = InteractionBlock(32, 32, True, False, ModelConfig(isolated_relational_shortcut=gated))
    with torch.no_grad():
        h = block.act(block.object_norm(block.object_conv(x, nb)))
        assert torch.equal(block(x, nb, nb)[-1], h[-1]) == gated


@pytest.mark.parametrize("rule,hard", [("membership", False), ("argmax", True)])
def test_rigid_fit_ids(monkeypatch, rule, hard):
    model = wg.DynamicsModel(ModelConfig(rigid_fit_ids=rule)).eval()
    positions, quats, ids = touching_objects(40)
    soft = torch.softmax(3 * torch.eye(3)[ids] + torch.rand(len(ids), 3), 1)
    seen = []
    fit = model.net._fit_objects
    monkeypatch.setattr(model.net, "_fit_objects", lambda *a: seen.append(a[-1]) or fit(*a))
    with torch.no_grad():
        model(positions, quats, soft)
    assert seen == [hard]
    # The argmax fit of soft ids is the hard-id fit of their argmax.
    x, target = positions[2], positions[2] + torch.randn(len(ids), 3) * 0.001
    offsets = torch.tensor([0, len(ids)])
    own = soft.argmax(1)  # one scene: (scene, object) numbers are the objects
    a = ObjectCentricNetwork._fit_objects(x, target, soft, offsets, own, hard=True)
    b = ObjectCentricNetwork._fit_objects(x, target, torch.eye(3)[own], offsets, own, hard=True)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize("soft", [False, True])
def test_paper_model_steps_planned_as_eager(soft):
    torch.manual_seed(0)
    model = wg.DynamicsModel(ModelConfig.paper()).eval()
    positions, quats, ids = touching_objects(100)
    if soft:
        ids = torch.softmax(torch.randn(len(ids), 3) * 3, 1)
    with torch.no_grad():
        x, q = model(positions, quats, ids)
        plan = model.plan(positions, quats, ids)
        px, pq = model(positions, quats, ids, plan=plan)
    assert int(plan.flags) == 0
    assert torch.allclose(px, x, atol=1e-5) and torch.allclose(pq, q, atol=1e-5)
