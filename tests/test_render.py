"""The tile-based Warp rasteriser against the dense torch reference, finite differences, and object IDs."""

import pytest
import torch
import warp as wp
from conftest import DEVICES, random_gaussians

import warpgs as wg
from warpgs.kernels import reference as ref
from warpgs.utils.checks import trusted_values

W, H = 40, 30


def cameras(num=2, device="cpu"):
    return wg.Cameras.ring(num_cameras=num, width=W, height=H, radius=0.6, elevation=0.4,
                           target=(0.0, 0.0, 0.1)).to(device)


def scene(kind: str, n=60, sh_degree=3, seed=0):
    g = random_gaussians(n, sh_degree=sh_degree, seed=seed)
    means = g.means + torch.tensor([0.0, 0.0, 0.1])
    log_scales, logits = g.log_scales, g.logit_opacities
    if kind == "behind_and_off_screen":
        means = means.clone()
        means[:10] = torch.tensor([0.9, 0.9, 0.7]) + 0.3 * torch.randn(10, 3)  # behind / beside cameras
        means[10:20] += torch.tensor([3.0, -3.0, 0.0])  # far off screen
    elif kind == "tiny_and_huge":
        log_scales = log_scales.clone()
        log_scales[:20] = -9.0
        log_scales[20:25] = torch.log(torch.tensor(0.5))
    elif kind == "opacity_extremes":
        logits = logits.clone()
        logits[:20] = -8.0  # below 1/255 -> culled
        logits[20:40] = 8.0  # alpha clamps at 0.99
    return g.replace(means=means, log_scales=log_scales, logit_opacities=logits)


def reference(g: wg.Gaussians, cams: wg.Cameras, background=None, sh_degree=None):
    return ref.render(g.means.cpu(), g.quats.cpu(), g.log_scales.cpu(), g.logit_opacities.cpu(), g.sh.cpu(),
                      cams.K.cpu(), cams.w2c.cpu(), cams.width, cams.height,
                      None if background is None else background.cpu(), sh_degree)


KINDS = ["plain", "behind_and_off_screen", "tiny_and_huge", "opacity_extremes"]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_forward_matches_dense_reference(device, kind, sh_degree):
    g = scene(kind, sh_degree=sh_degree, seed=sh_degree)
    cams = cameras(3)
    bg = torch.tensor([0.1, 0.2, 0.3])
    out = wg.render(g.to(device), cams.to(device), background=bg.to(device))
    rgb, alpha, depth = reference(g, cams, background=bg)
    assert out.rgb.shape == (3, H, W, 3) and out.alpha.shape == (3, H, W) and out.depth.shape == (3, H, W)
    assert (out.rgb.cpu() - rgb).abs().max() <= 1e-4
    assert (out.alpha.cpu() - alpha).abs().max() <= 1e-4
    assert (out.depth.cpu() - depth).abs().max() <= 1e-4
    assert float(alpha.max()) > 0.5  # the scene is actually visible


def test_lower_sh_degree_and_empty_scene():
    g = scene("plain", sh_degree=3)
    cams = cameras()
    out = wg.render(g, cams, sh_degree=1)
    rgb, _, _ = reference(g, cams, sh_degree=1)
    assert (out.rgb - rgb).abs().max() <= 1e-4
    empty = wg.Gaussians(torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 1, 3))
    out = wg.render(empty, cams, background=torch.tensor([1.0, 0.5, 0.0]))
    assert torch.equal(out.rgb, torch.tensor([1.0, 0.5, 0.0]).expand(2, H, W, 3))
    assert torch.equal(out.alpha, torch.zeros(2, H, W)) and torch.equal(out.depth, torch.zeros(2, H, W))


@pytest.mark.parametrize("device", DEVICES)
def test_packed_scenes_render_like_separate_scenes(device):
    a, b = scene("plain", n=40, seed=1), scene("tiny_and_huge", n=30, sh_degree=3, seed=2)
    cams = cameras(4)
    packed = wg.Gaussians.pack([a, b]).to(device)
    out = wg.render(packed, cams.to(device))  # cameras 0, 1 -> scene 0; 2, 3 -> scene 1
    cams = cams.to(device)
    sep = torch.cat([wg.render(a.to(device), cams[:2]).rgb, wg.render(b.to(device), cams[2:]).rgb])
    assert (out.rgb - sep).abs().max() <= 1e-5
    out = wg.render(packed, cams, camera_scenes=torch.tensor([1, 1, 0, 0], device=device))
    assert (out.rgb[0] - wg.render(b.to(device), cams[:1]).rgb[0]).abs().max() <= 1e-5
    with trusted_values():  # only the largest scene is read back
        trusted = wg.render(packed, cams, camera_scenes=torch.tensor([1, 1, 0, 0], device=device))
    assert torch.equal(trusted.rgb, out.rgb)
    with pytest.raises(ValueError, match=r"camera_scenes: values must lie in \[0, 2\)"):
        wg.render(packed, cams, camera_scenes=torch.tensor([0, 2, 0, 0], device=device))


def _grads(fn, g: wg.Gaussians, cotangents):
    fields = [t.detach().clone().requires_grad_() for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh)]
    outs = fn(fields)
    loss = sum((o * c).sum() for o, c in zip(outs, cotangents))
    return torch.autograd.grad(loss, fields)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", KINDS)
def test_gradients_match_reference_autograd(device, kind):
    g = scene(kind, n=50, seed=7)
    cams = cameras(2)
    gen = torch.Generator().manual_seed(0)
    cot = [torch.randn(2, H, W, 3, generator=gen), torch.randn(2, H, W, generator=gen),
           torch.randn(2, H, W, generator=gen)]

    def ours(f):
        o = wg.render(wg.Gaussians(*[t.to(device) for t in f]), cams.to(device))
        return [o.rgb.cpu(), o.alpha.cpu(), o.depth.cpu()]

    def theirs(f):
        return ref.render(*f, cams.K, cams.w2c, W, H)

    for name, a, b in zip(["means", "quats", "log_scales", "logit_opacities", "sh"], _grads(ours, g, cot),
                          _grads(theirs, g, cot)):
        rel = (a - b).norm() / b.norm().clamp_min(1e-12)
        assert rel <= 1e-3, f"{name}: relative error {rel:.2e}"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("used", ["rgb", "alpha", "depth"])
def test_gradients_of_one_summed_output(device, used):
    """A loss of one output: its gradient is a broadcast scalar (stride 0), the others' None."""
    g = scene("plain", n=40, seed=3)
    cams = cameras(2)
    fields = [t.detach().clone().requires_grad_() for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh)]
    out = wg.render(wg.Gaussians(*[t.to(device) for t in fields]), cams.to(device))
    ours = torch.autograd.grad(getattr(out, used).sum(), fields)
    rgb, alpha, depth = ref.render(*fields, cams.K, cams.w2c, W, H)
    theirs = torch.autograd.grad({"rgb": rgb, "alpha": alpha, "depth": depth}[used].sum(), fields,
                                 allow_unused=True, materialize_grads=True)  # alpha does not depend on sh
    for name, a, b in zip(["means", "quats", "log_scales", "logit_opacities", "sh"], ours, theirs):
        assert (a - b).norm() <= 1e-3 * b.norm(), name


def test_cached_camera_arguments_follow_reassigned_matrices():
    """The renderer keeps each Cameras' kernel arguments; assigning K / w2c drops them, and
    copies and pickles build their own."""
    import copy
    import pickle

    g = scene("plain", n=30)
    cams, other = cameras(2), wg.Cameras.ring(num_cameras=2, width=W, height=H, radius=0.8, elevation=0.2,
                                              target=(0.0, 0.0, 0.1))
    wg.render(g, cams)
    cams.w2c, cams.K = other.w2c, other.K
    assert torch.equal(wg.render(g, cams).rgb, wg.render(g, other).rgb)
    for clone in (copy.deepcopy(cams), pickle.loads(pickle.dumps(cams))):
        assert torch.equal(wg.render(g, clone).rgb, wg.render(g, other).rgb)


@pytest.mark.parametrize("device", DEVICES)
def test_render_graph_is_freed_without_the_garbage_collector(device):
    """The autograd node must not hold its own outputs: that cycle kept every render's buffers
    (~70 MB a call at 100k Gaussians) until a collection, and each call allocated afresh."""
    import gc
    import weakref

    g = scene("plain", n=30)
    fields = [t.to(device).requires_grad_(True) for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh)]
    cams = cameras(2, device)
    gc.collect()
    gc.disable()
    try:
        for backward in (False, True):
            out = wg.render(wg.Gaussians(*fields), cams)
            refs = [weakref.ref(t) for t in (out.rgb, out.alpha, out.depth)]
            if backward:
                (out.rgb.sum() + out.depth.sum()).backward()
            del out
            assert all(r() is None for r in refs), f"outputs outlived their last reference (backward={backward})"
    finally:
        gc.enable()


@pytest.fixture
def cpu_blocks():
    """CPU launches with real blocks (Warp's cooperative fibers): the compositing's block-wide
    batches and barriers then run with 256 lanes, as on CUDA, instead of one."""
    previous = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = previous


@pytest.mark.parametrize("kind", ["plain", "opacity_extremes"])
def test_block_batches_match_the_reference_with_cpu_blocks(cpu_blocks, kind):
    g = scene(kind, n=800, seed=5)  # up to ~620 Gaussians a tile: several batches of 256
    cams = cameras(2)
    gen = torch.Generator().manual_seed(2)
    cot = [torch.randn(2, H, W, 3, generator=gen), torch.randn(2, H, W, generator=gen),
           torch.randn(2, H, W, generator=gen)]
    rgb, alpha, depth = ref.render(g.means, g.quats, g.log_scales, g.logit_opacities, g.sh, cams.K, cams.w2c, W, H)
    out = wg.render(g, cams)
    for ours, theirs in ((out.rgb, rgb), (out.alpha, alpha), (out.depth, depth)):
        assert (ours - theirs).abs().max() <= 1e-4
    grads = _grads(lambda f: (lambda o: [o.rgb, o.alpha, o.depth])(wg.render(wg.Gaussians(*f), cams)), g, cot)
    expected = _grads(lambda f: ref.render(*f, cams.K, cams.w2c, W, H), g, cot)
    for name, a, b in zip(["means", "quats", "log_scales", "logit_opacities", "sh"], grads, expected):
        assert (a - b).norm() / b.norm().clamp_min(1e-12) <= 1e-3, name


def test_the_cpu_compositing_is_the_block_compositing_bit_for_bit(monkeypatch):
    """On the CPU (a block of one thread) each pixel walks its tile's list alone: the same images, Gamma
    included, over packed scenes, as the block-batched kernel there."""
    from warpgs.kernels import raster

    g, _ = _object_scene()
    packed = wg.Gaussians.pack([g, scene("opacity_extremes", n=800, sh_degree=0, seed=5)])
    cams = wg.Cameras.ring(num_cameras=4, width=64, height=48, radius=0.5, elevation=0.35, target=(0, 0, 0.05))
    labels = torch.randint(0, 4, (4, 48, 64), generator=torch.Generator().manual_seed(3))

    def composite():
        out = wg.render(packed, cams)
        return [out.rgb, out.alpha, out.depth, wg.rendering_contributions(packed, cams, labels, 3)]

    assert not wp.config.enable_cpu_blocks
    per_pixel = composite()
    monkeypatch.setattr(raster, "rasterize_forward_cpu_kernel", raster.rasterize_forward_kernel)
    batched = composite()
    assert per_pixel[3].max() > 0.5 and per_pixel[1].max() > 0.9
    for ours, theirs in zip(per_pixel, batched):
        assert torch.equal(ours, theirs)


def test_gradients_match_float64_finite_differences():
    g = scene("plain", n=4, sh_degree=1, seed=11)
    g = g.replace(log_scales=torch.tensor([[-2.2, -3.0, -3.6]]).repeat(4, 1), logit_opacities=torch.full((4,), -0.5))
    cams = cameras(1)
    gen = torch.Generator().manual_seed(1)
    cot = [torch.randn(1, H, W, 3, generator=gen), torch.randn(1, H, W, generator=gen)]
    ours = _grads(lambda f: (lambda o: [o.rgb, o.alpha])(wg.render(wg.Gaussians(*f), cams)), g, cot)
    fields64 = [t.double() for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh)]
    K64, w2c64 = cams.K.double(), cams.w2c.double()

    def loss64(fs):
        rgb, alpha, _ = ref.render(*fs, K64, w2c64, W, H)
        return float((rgb * cot[0].double()).sum() + (alpha * cot[1].double()).sum())

    h = 1e-6
    for f, (name, grad) in enumerate(zip(["means", "quats", "log_scales", "logit_opacities", "sh"], ours)):
        flat = fields64[f].reshape(-1)
        fd = torch.zeros(flat.numel(), dtype=torch.float64)
        for i in range(flat.numel()):
            plus = [t.clone() for t in fields64]
            minus = [t.clone() for t in fields64]
            plus[f].view(-1)[i] += h
            minus[f].view(-1)[i] -= h
            fd[i] = (loss64(plus) - loss64(minus)) / (2 * h)
        assert fd.norm() > 1e-3, f"{name}: the test scene does not depend on this field"
        rel = (grad.double().reshape(-1) - fd).norm() / fd.norm()
        assert rel <= 1e-3, f"{name}: relative error {rel:.2e} against finite differences"


def _object_scene(seed=0):
    """Three compact objects (clusters), each coloured pure red, green or blue."""
    gen = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[-0.12, 0.0, 0.06], [0.0, 0.1, 0.06], [0.12, -0.05, 0.06]])
    ids = torch.arange(3).repeat_interleave(40)
    means = centres[ids] + 0.02 * torch.randn(120, 3, generator=gen)
    sh = torch.zeros(120, 1, 3)
    sh[torch.arange(120), 0, ids] = 0.5 / 0.28209479177387814
    sh[:, 0, :] -= 0.5 / 0.28209479177387814  # one-hot rgb: 1 in the object's channel, 0 elsewhere
    g = wg.Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(120, 1), torch.full((120, 3), -4.3),
                     torch.full((120,), 3.0), sh)
    return g, ids


@pytest.mark.parametrize("device", DEVICES)
def test_object_ids_recovered_from_four_views(device):
    g, ids = _object_scene()
    cams = wg.Cameras.ring(num_cameras=4, width=64, height=48, radius=0.5, elevation=0.35, target=(0, 0, 0.05))
    out = wg.render(g.to(device), cams.to(device))
    labels = torch.where(out.alpha > 0.3, out.rgb.argmax(-1) + 1, torch.zeros_like(out.alpha, dtype=torch.int64))
    gamma = wg.rendering_contributions(g.to(device), cams.to(device), labels, 3)
    assert gamma.shape == (120, 4, 3)
    rgamma = ref.rendering_contributions(g.means, g.quats, g.log_scales, g.logit_opacities, g.sh, cams.K, cams.w2c,
                                         64, 48, labels.cpu(), 3)
    assert (gamma.cpu() - rgamma).abs().max() <= 1e-5
    voted = wg.assign_object_ids(gamma, mode="vote").cpu()
    seen = voted >= 0
    assert seen.float().mean() > 0.9
    assert torch.equal(voted[seen], ids[seen])
    soft = wg.assign_object_ids(gamma, mode="soft").cpu()
    assert torch.allclose(soft.sum(1), torch.ones(120)) and torch.equal(soft.argmax(1)[seen], ids[seen])
    g_ids = g.replace(object_ids=voted.clamp_min(0))  # usable as Gaussians.object_ids
    assert g_ids.num_objects == 3


def test_vote_ties_abstention_and_soft():
    gamma = torch.zeros(3, 4, 2)
    gamma[0, 0, 0], gamma[0, 1, 1], gamma[0, 2, 1], gamma[0, 3, 0] = 0.9, 0.2, 0.3, 0.4  # 2:2 tie, total 1.3 vs 0.5
    gamma[1, :, 1] = 0.1  # unanimous for object 1
    # gaussian 2: never inside any mask -> -1
    assert wg.assign_object_ids(gamma, min_share=0.0).tolist() == [0, 1, -1]
    # Hidden in three views, a Gaussian still adds a little to the occluder's mask there: those views abstain.
    hidden = torch.zeros(1, 4, 2)
    hidden[0, 0, 0], hidden[0, 1:, 1] = 0.8, 0.05
    assert wg.assign_object_ids(hidden, min_share=0.0).tolist() == [1]  # the paper's vote
    assert wg.assign_object_ids(hidden).tolist() == [0]
    assert wg.assign_object_ids(hidden, min_share=0.07).tolist() == [0]
    assert wg.assign_object_ids(hidden, min_share=0.06).tolist() == [1]  # 0.05 >= 0.06 * 0.8: they vote
    with pytest.raises(ValueError, match="min_share"):
        wg.assign_object_ids(hidden, min_share=1.5)
    soft = wg.assign_object_ids(gamma, mode="soft", temperature=0.5)
    assert torch.allclose(soft[0], torch.softmax(torch.tensor([1.3, 0.5]) / 0.5, 0))
    with pytest.raises(ValueError, match="mode"):
        wg.assign_object_ids(gamma, mode="max")
    with pytest.raises(ValueError, match="gamma: expected shape"):
        wg.assign_object_ids(torch.zeros(3, 4))


def test_bad_inputs():
    g, cams = scene("plain"), cameras()
    with pytest.raises(TypeError, match="gaussians: expected warpgs.Gaussians"):
        wg.render(g.means, cams)
    with pytest.raises(TypeError, match="cameras: expected warpgs.Cameras"):
        wg.render(g, cams.K)
    with pytest.raises(ValueError, match="background: expected shape"):
        wg.render(g, cams, background=torch.zeros(4))
    with pytest.raises(ValueError, match="background: contains NaN"):
        wg.render(g, cams, background=torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match="sh_degree: expected an int in 0..3"):
        wg.render(g, cams, sh_degree=4)
    with pytest.raises(ValueError, match="cannot be split evenly"):
        wg.render(wg.Gaussians.pack([g, g]), cameras(3))
    with pytest.raises(ValueError, match="camera_scenes: values"):
        wg.render(g, cams, camera_scenes=torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="labels: expected shape"):
        wg.rendering_contributions(g, cams, torch.zeros(2, H, W + 1, dtype=torch.int64), 2)
    with pytest.raises(ValueError, match="labels: values must lie"):
        wg.rendering_contributions(g, cams, torch.full((2, H, W), 3), 2)
    with pytest.raises(ValueError, match="num_objects"):
        wg.rendering_contributions(g, cams, torch.zeros(2, H, W, dtype=torch.int64), 0)


@pytest.mark.gpu
@pytest.mark.parametrize("device", DEVICES[1:])
def test_wrong_device_is_refused(device):
    with pytest.raises(ValueError, match="cameras: on device"):
        wg.render(scene("plain").to(device), cameras())


def test_denoised_ids_put_stray_gaussians_back_and_keep_patches():
    gen = torch.Generator().manual_seed(0)
    a = torch.rand(200, 3, generator=gen) * 0.04  # two 4 cm cubes of Gaussians, 10 cm apart
    b = torch.rand(200, 3, generator=gen) * 0.04 + torch.tensor([0.1, 0.0, 0.0])
    lone = torch.tensor([[0.5, 0.5, 0.5]])  # no neighbour within the radius: keeps its id
    means = torch.cat([a, b, lone])
    truth = torch.cat([torch.zeros(200), torch.ones(200), torch.full((1,), 2)]).long()
    noisy = truth.clone()
    stray = torch.randperm(200, generator=gen)[:12]
    noisy[stray] = 1  # a few of a's Gaussians voted into b by noisy views
    assert torch.equal(wg.denoise_object_ids(means, noisy), truth)
    patch = b[:, 0] < 0.11  # a quarter of b's cube: a coherent region, not noise
    patched = truth.clone()
    patched[200:400][patch] = 2
    kept = wg.denoise_object_ids(means, patched)
    assert (kept[200:400][patch] == 2).float().mean() > 0.8
    assert torch.equal(wg.denoise_object_ids(means, truth), truth)
    with pytest.raises(ValueError, match="object_ids: expected ids >= 0"):
        wg.denoise_object_ids(means, truth - 1)
    with pytest.raises(TypeError, match="object_ids"):
        wg.denoise_object_ids(means, truth.float())
