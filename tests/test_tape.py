"""Gradients on a user's wp.Tape: the Warp-array entry points and wg.step, against torch autograd and
finite differences. Losses are random linear functionals of the outputs (fixed cotangents)."""

import pytest
import torch
import warp as wp
from conftest import DEVICES, random_gaussians

import warpgs as wg
from warpgs.kernels import reference as ref
from warpgs.utils.bridge import wxyz_to_xyzw


@wp.kernel
def dot_flat(a: wp.array(dtype=float), c: wp.array(dtype=float), loss: wp.array(dtype=float)):
    i = wp.tid()
    wp.atomic_add(loss, 0, a[i] * c[i])


@wp.kernel
def dot_flat64(a: wp.array(dtype=wp.float64), c: wp.array(dtype=wp.float64), loss: wp.array(dtype=wp.float64)):
    i = wp.tid()
    wp.atomic_add(loss, 0, a[i] * c[i])


def _scalar(a: wp.array):
    return wp.float64 if wp.to_torch(a).dtype == torch.float64 else wp.float32


def _flat(a: wp.array) -> wp.array:
    """A 1-D scalar view of ``a`` that shares its gradient buffer (so the loss kernel's adjoint reaches it)."""
    return a.flatten().view(_scalar(a)).flatten()


def _loss(outputs, cotangents):
    """On the tape: sum_i <outputs_i, c_i> into a (1,) array."""
    dt = _scalar(outputs[0])
    loss = wp.zeros(1, dtype=dt, requires_grad=True, device=outputs[0].device)
    for a, c in zip(outputs, cotangents):
        flat = _flat(a)
        wp.launch(dot_flat64 if dt == wp.float64 else dot_flat, dim=flat.shape[0],
                  inputs=[flat, wp.from_torch(c.reshape(-1).contiguous().to(wp.to_torch(a).dtype))], outputs=[loss],
                  device=a.device)
    return loss


def _leaf(t, dtype):
    return wp.from_torch(t.detach().clone().contiguous(), dtype=dtype, requires_grad=True)


def _grad(a) -> torch.Tensor:
    return wp.to_torch(a.grad).clone()


@pytest.mark.parametrize("device", DEVICES)
def test_render_on_tape_matches_torch_and_finite_differences(device):
    g = random_gaussians(12, sh_degree=1, seed=11)
    g = g.replace(means=g.means + torch.tensor([0.0, 0.0, 0.1]),
                  log_scales=torch.tensor([[-2.2, -3.0, -3.6]]).repeat(12, 1),
                  logit_opacities=torch.full((12,), -0.5)).to(device)
    cams = wg.Cameras.ring(num_cameras=4, width=32, height=24, radius=0.6, elevation=0.4,
                           target=(0.0, 0.0, 0.1)).to(device)
    gen = torch.Generator().manual_seed(1)
    cot = [torch.randn(4, 24, 32, 3, generator=gen).to(device), torch.randn(4, 24, 32, generator=gen).to(device),
           torch.randn(4, 24, 32, generator=gen).to(device)]
    arrays = [_leaf(g.means, wp.vec3), _leaf(wxyz_to_xyzw(g.quats), wp.quat), _leaf(g.log_scales, wp.vec3),
              _leaf(g.logit_opacities, wp.float32), _leaf(g.sh, wp.vec3)]
    with wp.Tape() as tape:
        outputs = wg.arrays.render(*arrays, cams)
        loss = _loss(outputs, cot)
    tape.backward(loss)
    # torch autograd on the same inputs and cotangents
    leaves = [t.detach().clone().requires_grad_() for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh)]
    out = wg.render(wg.Gaussians(*leaves), cams)
    torch_loss = sum((o * c).sum() for o, c in zip((out.rgb, out.alpha, out.depth), cot))
    torch_loss.backward()
    assert float(loss.numpy()[0]) == pytest.approx(torch_loss.item(), rel=1e-4, abs=1e-4)
    for name, a, t in zip(["means", "quats", "log_scales", "logit_opacities", "sh"], arrays, leaves):
        expected = t.grad if name != "quats" else wxyz_to_xyzw(t.grad)
        torch.testing.assert_close(_grad(a), expected, rtol=1e-4, atol=1e-5, msg=name)

    # Finite differences of the dense float64 reference, along a random direction per field.
    fields64 = [t.detach().cpu().double() for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh)]
    K64, w2c64 = cams.K.cpu().double(), cams.w2c.cpu().double()
    cot64 = [c.cpu().double() for c in cot]

    def loss64(fs):
        return float(sum((o * c).sum() for o, c in zip(ref.render(*fs, K64, w2c64, 32, 24), cot64)))

    for f, (name, a) in enumerate(zip(["means", "quats", "log_scales", "logit_opacities", "sh"], arrays)):
        d = torch.randn(fields64[f].shape, generator=gen, dtype=torch.float64)
        plus, minus = list(fields64), list(fields64)
        plus[f], minus[f] = fields64[f] + 1e-6 * d, fields64[f] - 1e-6 * d
        fd = (loss64(plus) - loss64(minus)) / 2e-6
        grad = _grad(a).cpu().double()
        if name == "quats":
            grad = grad[:, [3, 0, 1, 2]]  # back to w, x, y, z
        assert abs(fd) > 1e-2, f"{name}: the test scene does not depend on this field"
        assert float((grad * d).sum()) == pytest.approx(fd, rel=2e-3), name


@pytest.mark.parametrize("device", DEVICES)
def test_knn_aggregate_on_tape(device):
    gen = torch.Generator().manual_seed(2)
    n, k, cin, cmid = 60, 8, 3, 4
    points = (torch.rand(n, 3, generator=gen) * 0.1).to(device)
    x = torch.randn(n, cin, generator=gen, dtype=torch.float64).to(device)
    w = torch.randn(n, k, cmid, generator=gen, dtype=torch.float64).to(device)
    m = torch.rand(n, k, generator=gen, dtype=torch.float64).to(device)
    cot = torch.randn(n, cin * cmid, generator=gen, dtype=torch.float64).to(device)
    idx, d2 = wg.arrays.knn(wp.from_torch(points.contiguous(), dtype=wp.vec3), k, 0.05)
    ref_idx, ref_d2 = wg.ops.knn(points, k, 0.05)
    assert torch.equal(wp.to_torch(idx), ref_idx) and torch.equal(wp.to_torch(d2), ref_d2)
    xa, wa, ma = (wp.from_torch(t.clone(), requires_grad=True) for t in (x, w, m))
    with wp.Tape() as tape:
        out = wg.arrays.masked_pointconv_aggregate(xa, wa, idx, ma)
        loss = _loss([out], [cot])
    tape.backward(loss)
    leaves = [t.clone().requires_grad_() for t in (x, w, m)]
    torch_out = wg.ops.masked_pointconv_aggregate(leaves[0], leaves[1], ref_idx, leaves[2])
    (torch_out * cot).sum().backward()
    for name, a, t in zip("xwm", (xa, wa, ma), leaves):
        torch.testing.assert_close(_grad(a), t.grad, rtol=1e-10, atol=1e-12, msg=name)
    # finite differences in float64 (the op is linear in x and w, rational in m)
    f = lambda x_, w_, m_: float((wg.ops.masked_pointconv_aggregate(x_, w_, ref_idx, m_) * cot).sum())  # noqa: E731
    for which, t in enumerate((x, w, m)):
        d = torch.randn(t.shape, generator=gen, dtype=torch.float64).to(device)
        args = [x, w, m]
        plus, minus = list(args), list(args)
        plus[which], minus[which] = t + 1e-6 * d, t - 1e-6 * d
        fd = (f(*plus) - f(*minus)) / 2e-6
        assert float((_grad((xa, wa, ma)[which]) * d).sum()) == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_fit_rigid_on_tape(device):
    gen = torch.Generator().manual_seed(3)
    n = 40
    src = torch.randn(n, 3, generator=gen, dtype=torch.float64).to(device)
    dst = (src @ torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))[0].to(device).T
           + 0.01 * torch.randn(n, 3, generator=gen, dtype=torch.float64).to(device))
    seg = (torch.arange(n) % 2).to(device)
    wts = torch.rand(n, generator=gen, dtype=torch.float64).to(device) + 0.1
    cot = [torch.randn(2, 3, 3, generator=gen, dtype=torch.float64).to(device),
           torch.randn(2, 3, generator=gen, dtype=torch.float64).to(device)]
    sa, da = _leaf(src, wp.vec3d), _leaf(dst, wp.vec3d)
    wa = wp.from_torch(wts.clone(), requires_grad=True)
    with wp.Tape() as tape:
        R, t = wg.arrays.fit_rigid(sa, da, wp.from_torch(seg), 2, wa)
        loss = _loss([R, t], cot)
    tape.backward(loss)
    leaves = [v.clone().requires_grad_() for v in (src, dst, wts)]
    R2, t2 = wg.ops.fit_rigid(leaves[0], leaves[1], seg, 2, leaves[2])
    ((R2 * cot[0]).sum() + (t2 * cot[1]).sum()).backward()
    for name, a, v in zip(["src", "dst", "weights"], (sa, da, wa), leaves):
        torch.testing.assert_close(_grad(a), v.grad, rtol=1e-9, atol=1e-11, msg=name)
    f = lambda s_: float(sum((o * c).sum() for o, c in zip(wg.ops.fit_rigid(s_, dst, seg, 2, wts), cot)))  # noqa: E731
    d = torch.randn(n, 3, generator=gen, dtype=torch.float64).to(device)
    fd = (f(src + 1e-6 * d) - f(src - 1e-6 * d)) / 2e-6
    assert float((_grad(sa) * d).sum()) == pytest.approx(fd, rel=1e-5)


def _ball_and_pins(device):
    gen = torch.Generator().manual_seed(0)
    objects = [((-0.06, 0.0, 0.035), 0.035, (0.02, 0.0, 0.0)), ((0.0, 0.0, 0.05), 0.015, (0.0, 0.0, 0.0))]
    xs, vs, ids = [], [], []
    for k, (c, r, v) in enumerate(objects):
        d = torch.nn.functional.normalize(torch.randn(80, 3, generator=gen), dim=1)
        xs.append(torch.tensor(c) + d * torch.tensor([r, r, r if k == 0 else 0.05]))
        vs.append(torch.tensor(v).expand(80, 3))
        ids.append(torch.full((80,), k))
    x, v = torch.cat(xs), torch.cat(vs)
    return torch.stack([x - 2 * v, x - v, x]).to(device), torch.cat(ids).to(device)


def _torch_rollout(model, positions, quats, ids, steps=3):
    history = list(positions.unbind(0))
    for _ in range(steps):
        x, quats = model(torch.stack(history[-3:]), quats, ids)
        history.append(x)
    return history[-1], quats


@pytest.mark.parametrize("device", DEVICES)
def test_three_step_rollout_through_step_on_tape(device):
    torch.manual_seed(0)
    model = wg.DynamicsModel(wg.ModelConfig(widths=[8, 16, 16], k=8)).to(device)
    positions, ids = _ball_and_pins(device)
    n = positions.shape[1]
    quats = torch.tensor([[1.0, 0, 0, 0]], device=device).repeat(n, 1)
    gen = torch.Generator().manual_seed(4)
    cot_x, cot_q = torch.randn(n, 3, generator=gen).to(device), torch.randn(n, 4, generator=gen).to(device)
    # Warp path: three steps, each into its own state, on one tape.
    states = [wg.State(_leaf(positions, wp.vec3), _leaf(wxyz_to_xyzw(quats), wp.quat), wp.from_torch(ids.clone()))]
    for _ in range(3):
        s = states[-1]
        states.append(wg.State(wp.zeros_like(s.positions, requires_grad=True),
                               wp.zeros_like(s.rotations, requires_grad=True), s.object_ids))
    model.zero_grad()
    with wp.Tape() as tape:
        for a, b in zip(states[:-1], states[1:]):
            wg.step(model, a, b)
        final = states[-1]
        loss = _loss([final.positions, final.rotations],
                     [torch.cat([torch.zeros(2, n, 3, device=device), cot_x[None]]), wxyz_to_xyzw(cot_q)])
    tape.backward(loss)
    warp_param_grads = [p.grad.clone() for p in model.parameters()]
    # torch path
    model.zero_grad()
    x0 = positions.clone().requires_grad_()
    q0 = quats.clone().requires_grad_()
    x, q = _torch_rollout(model, x0, q0, ids)
    torch_loss = (x * cot_x).sum() + (q * cot_q).sum()
    torch_loss.backward()
    assert float(loss.numpy()[0]) == pytest.approx(torch_loss.item(), rel=1e-4)
    torch.testing.assert_close(_grad(states[0].positions), x0.grad, rtol=1e-3, atol=1e-5)
    torch.testing.assert_close(_grad(states[0].rotations), wxyz_to_xyzw(q0.grad), rtol=1e-3, atol=1e-5)
    for a, p in zip(warp_param_grads, model.parameters()):
        torch.testing.assert_close(a, p.grad, rtol=1e-3, atol=1e-6)
    # finite differences in float64 along the initial velocity of the ball
    model64 = model.double()
    d = torch.zeros_like(positions, dtype=torch.float64)
    d[0, ids == 0] = torch.tensor([-2.0, 0.0, 0.0], dtype=torch.float64, device=device)  # x_{t-2} = x - 2 v
    d[1, ids == 0] = torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64, device=device)
    with torch.no_grad():
        def f(delta):
            x_, q_ = _torch_rollout(model64, (positions.double() + delta * d), quats.double(), ids)
            return float((x_ * cot_x.double()).sum() + (q_ * cot_q.double()).sum())
        fd = (f(1e-7) - f(-1e-7)) / 2e-7
    directional = float((_grad(states[0].positions).double() * d).sum())
    assert abs(fd) > 1e-2, "the loss does not depend on the ball's velocity"
    assert directional == pytest.approx(fd, rel=2e-3)


def test_step_on_tape_refuses_shared_states():
    model = wg.DynamicsModel(wg.ModelConfig(widths=[8, 16, 16], k=8))
    positions, ids = _ball_and_pins("cpu")
    s = wg.State(_leaf(positions, wp.vec3), _leaf(wxyz_to_xyzw(torch.tensor([[1.0, 0, 0, 0]]).repeat(160, 1)), wp.quat),
                 wp.from_torch(ids))
    with wp.Tape(), pytest.raises(ValueError, match="must not share arrays"):
        wg.step(model, s, s)
