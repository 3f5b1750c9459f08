"""Varied training data, the cross-simulator split and the physics priors."""

import json

import numpy as np
import pytest
import torch

from warpgs.baselines import REFERENCE_PREDICTORS
from warpgs.core import ops
from warpgs.core.cameras import Cameras
from warpgs.data.default import CROSS_SPEC, DEFAULT_SPEC
from warpgs.data.generate import depth_visibility, generate_benchmark, surface_gaussians
from warpgs.data.simulate import SimObject, SimScene, body_poses, sample_scene, simulate
from warpgs.data.variation import CROSS, VARIED, SceneRanges, SceneVariation, scene_rig, variation_from_spec
from warpgs.model import DynamicsModel, ModelConfig
from warpgs.model.networks import input_features, input_width
from warpgs.model.priors import CONTACT_HEIGHT, GRAVITY_PER_FRAME2, contact_slip, prior_step, sphere_fit
from warpgs.utils.conventions import FPS


def test_default_specs_vary_and_cross_differs_in_engine_rig_and_density():
    varied, cross = variation_from_spec(DEFAULT_SPEC), variation_from_spec(CROSS_SPEC)
    assert varied == VARIED and cross == CROSS
    assert varied.simulator == "xpbd" and cross.simulator == "mujoco"
    assert CROSS_SPEC["rig"] != DEFAULT_SPEC["rig"] and varied.visible_only == 0.5 and cross.visible_only == 1.0
    assert cross.gaussians_per_object[0] > DEFAULT_SPEC["gaussians_per_object"]
    assert variation_from_spec({}) == SceneVariation()  # no "variation": the fixed scheme
    json.dumps(DEFAULT_SPEC), json.dumps(CROSS_SPEC)  # the specs are recorded in benchmark.json


@pytest.mark.parametrize("value, match", [
    ({"simulator": "bullet"}, "variation.simulator"),
    ({"rig_jitter": 2.0}, "variation.rig_jitter"),
    ({"visible_only": 1.5}, "variation.visible_only: expected a share"),
    ({"gaussians_per_object": [50, 10]}, "variation.gaussians_per_object"),
    ({"scene_ranges": {"pin_radius": [0.02, 0.01]}}, "scene_ranges.pin_radius"),
    ({"scene_ranges": {"pin_layouts": ["circle"]}}, "scene_ranges.pin_layouts"),
    ({"scene_ranges": {"cubes": [0, 4]}}, "scene_ranges.cubes"),
    ({"scene_ranges": {"pins": [3, 40]}}, "at most 21 pins"),
    ({"scene_ranges": {"colour": 1}}, "colour"),
])
def test_bad_variation_names_the_field(value, match):
    with pytest.raises(ValueError, match=match):
        variation_from_spec({"variation": value})


def test_fixed_ranges_draw_the_fixed_scheme_and_varied_ranges_stay_inside_theirs():
    for scenario in ("bowling", "cube_stacks"):
        a, b = sample_scene(scenario, 11), sample_scene(scenario, 11, SceneRanges())
        assert [(o.size, o.mass, o.position) for o in a.objects] == [(o.size, o.mass, o.position) for o in b.objects]
    ranges = VARIED.scene_ranges
    layouts, rolling = set(), 0
    for seed in range(40):
        scene = sample_scene("bowling", seed, ranges)
        pins = [o for o in scene.objects if o.kind == "pin"]
        ball = scene.objects[0]
        assert ranges.pins[0] <= len(pins) <= ranges.pins[1]
        jitter = 1 + ranges.pin_size_jitter
        assert all(ranges.pin_radius[0] / jitter <= p.size[0] <= ranges.pin_radius[1] * jitter for p in pins)
        # Pins stand on the table and do not overlap.
        assert all(abs(p.position[2] - (p.size[0] + p.size[1])) < 1e-9 for p in pins)
        xy = np.array([p.position[:2] for p in pins])
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(pins))
        assert gaps.min() > 1.9 * min(p.size[0] for p in pins)
        rolling += np.linalg.norm(ball.spin) > 0
        if np.linalg.norm(ball.spin):  # rolling without slipping: |w| r = |v|, w across v
            assert np.linalg.norm(ball.spin) * ball.size[0] == pytest.approx(np.linalg.norm(ball.velocity))
            assert abs(np.dot(ball.spin, ball.velocity)) < 1e-9
        layouts.add(len({round(float(np.linalg.norm(p.position[:2] - xy[0])), 4) for p in pins}))
    assert 5 <= rolling <= 35  # about half the balls roll


@pytest.mark.parametrize("simulator", ["xpbd", "mujoco"])
def test_both_engines_drop_a_cube_at_g_and_rest_it_on_the_table(simulator):
    cube = SimObject("cube", (0.06,), 0.1, 0.5, (0.5, 0.5, 0.5), (0.0, 0.0, 0.5))
    z = np.array([state.body_q.numpy()[0, 2] for _, _, state in simulate(SimScene("cube_stacks", 0, [cube], 0.5),
                                                                          45, simulator=simulator)])
    t = np.arange(6) / FPS
    assert z[:6] == pytest.approx(0.5 - 0.5 * 9.81 * t ** 2, abs=2e-3)  # free fall before it lands
    assert z[-1] == pytest.approx(0.03, abs=2e-3)  # at rest on the table, half an edge up


def test_a_varied_rolling_ball_keeps_its_speed_on_xpbd():
    """What the training data must not teach: XPBD's restitution pass drags a rolling contact (a lone
    ball at 1.5 m/s slowed to 0.83 m/s in 20 frames with it on), which MuJoCo and the fixture's ball
    never do; only the drawn angular damping (up to 0.3 / s) may slow it, by a few per cent."""
    seeds = [s for s in range(40) if np.linalg.norm(sample_scene("bowling", s, VARIED.scene_ranges).objects[0].spin)]
    for seed in seeds[:2]:
        scene = sample_scene("bowling", seed, VARIED.scene_ranges)
        alone = SimScene("bowling", seed, scene.objects[:1], scene.table_friction,
                         angular_damping=scene.angular_damping)
        xy = np.array([s.body_q.numpy()[0, :2].copy() for _, _, s in simulate(alone, 21)])  # numpy() is a view
        speed = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert speed[-1] > 0.9 * speed[0], (seed, speed[0] * FPS, speed[-1] * FPS)


def test_mujoco_spins_a_rolling_ball_like_xpbd():
    ball = SimObject("ball", (0.035,), 0.3, 0.5, (0.5, 0.5, 0.5), (0.0, 0.0, 0.035), (1.0, 0.0, 0.0),
                     (0.0, 1.0 / 0.035, 0.0))
    ends = {}
    for simulator in ("xpbd", "mujoco"):
        states = [body_poses(s.body_q.numpy())[0] for _, _, s in simulate(SimScene("bowling", 0, [ball], 0.5), 10,
                                                                            simulator=simulator)]
        ends[simulator] = states[-1][:3, 3]
    for end in ends.values():  # 9 frames at ~1 m/s: rolling keeps its speed
        assert end[0] == pytest.approx(9 / FPS, rel=0.1) and abs(end[2] - 0.035) < 2e-3


def test_visible_only_is_a_share_of_scenes():
    drawn = [VARIED.scene_visible_only(seed) for seed in range(200)]
    assert 0.4 < np.mean(drawn) < 0.6  # VARIED: half the scenes, the others cover the whole surface
    assert not any(SceneVariation().scene_visible_only(seed) for seed in range(50))
    assert all(CROSS.scene_visible_only(seed) for seed in range(50))
    assert drawn == [VARIED.scene_visible_only(seed) for seed in range(200)]  # a scene's draw repeats


def test_visible_only_gaussians_leave_out_the_face_on_the_table():
    import trimesh

    edge = 0.1
    cams = Cameras.ring(4, radius=0.6, elevation=0.5, target=(0, 0, 0.05), width=160, height=120)
    pose = np.eye(4)
    pose[2, 3] = edge / 2
    # The depth images of the cube resting on the table (z = 0), ray cast per pixel (slab test).
    depth = np.zeros((4, 120, 160))
    v, u = np.mgrid[0:120, 0:160]
    lo, hi = np.array([-edge / 2, -edge / 2, 0.0]), np.array([edge / 2, edge / 2, edge])
    for c in range(4):
        K, c2w = cams.K[c].double().numpy(), cams.c2w[c].double().numpy()
        rays = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
        dirs, eye = rays.reshape(-1, 3) @ c2w[:3, :3].T, c2w[:3, 3]  # z-depth = ray parameter for these rays
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (lo - eye) / dirs, (hi - eye) / dirs
        near, far = np.minimum(t0, t1).max(1), np.maximum(t0, t1).min(1)
        table = np.where(dirs[:, 2] < 0, -eye[2] / dirs[:, 2], 0.0)
        depth[c] = np.where((near <= far) & (near > 0), near, table).reshape(120, 160)
    rng = np.random.default_rng(0)
    everything = surface_gaussians([trimesh.creation.box(extents=[edge] * 3)], [(0.5, 0.5, 0.5)], [pose], 400, rng)
    seen = surface_gaussians([trimesh.creation.box(extents=[edge] * 3)], [(0.5, 0.5, 0.5)], [pose], 400, rng,
                             depth_visibility(cams, depth))
    bottom = lambda g, inset=0.0: int(((g.means[:, 2] < 1e-4)  # noqa: E731
                                       & (g.means[:, :2].abs().amax(1) < edge / 2 - inset)).sum())
    # The face on the table is left out, but for a rim within the depth images' resolution.
    assert bottom(everything) > 30 and bottom(seen) < bottom(everything) / 4 and bottom(seen, inset=0.015) == 0
    assert len(seen) == 400  # enough of the seen surface to keep the count
    assert float(seen.means[:, 2].max()) == pytest.approx(edge, abs=1e-4)  # the top face is seen


def test_scene_rig_jitters_per_scene_within_its_bounds():
    base = Cameras.from_rig("table4", width=160, height=120)
    assert torch.equal(scene_rig("table4", 160, 120, 0.0, 5).w2c, base.w2c)
    a, b = scene_rig("table4", 160, 120, 0.3, 5), scene_rig("table4", 160, 120, 0.3, 6)
    assert not torch.allclose(a.w2c, b.w2c) and torch.equal(a.w2c, scene_rig("table4", 160, 120, 0.3, 5).w2c)
    distance = a.centers[:, :2].norm(dim=1)
    assert ((distance > 0.9 * 0.65) & (distance < 0.9 * 1.65)).all()
    with pytest.raises(ValueError, match="unknown camera rig"):
        scene_rig("nowhere", 160, 120, 0.3, 5)


def test_cross_scenes_are_mujoco_scenes_on_the_cross_rig(tmp_path):
    spec = {**CROSS_SPEC, "name": "cross-test", "num_frames": 6, "scenes": {"cube_stacks": {"test": 1}}}
    (scene,) = generate_benchmark(tmp_path, spec, progress=False)
    params = json.loads((scene / "gt" / "sim_params.json").read_text())
    assert params["simulator"].startswith("newton SolverMuJoCo") and params["cameras"] == 3
    assert params["gaussians_per_object"] == 150 and params["visible_only"]
    assert len(json.loads((scene / "camera_meta.json").read_text())["cam_id"]) == 3


def _window(n_objects=3, per_object=40, falling=True):
    """Positions (3, N, 3) of cubes moving rigidly: one falling, one resting on the table, one sliding."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.02, 0.02, (n_objects, per_object, 3))
    pts[..., 2] -= pts[..., 2].min(1, keepdims=True)  # on the table
    pts[0, :, 2] += 0.3  # in the air
    v = np.zeros((n_objects, 3))
    v[0, 2] = -0.02 if falling else 0.0
    v[2, 0] = 0.01
    x = np.stack([pts + (k - 2) * v[:, None] for k in range(3)]).reshape(3, -1, 3)
    ids = np.repeat(np.arange(n_objects), per_object)
    return torch.tensor(x, dtype=torch.float32), torch.from_numpy(ids)


@pytest.mark.parametrize("architecture", ["warpgs", "gs_dynamics"])
def test_an_untrained_model_is_its_prior(architecture):
    x, ids = _window()
    q = torch.zeros(len(ids), 4)
    q[:, 0] = 1
    still = DynamicsModel(ModelConfig(architecture=architecture, prior="still"))
    assert torch.allclose(still(x, q, ids)[0], x[2], atol=1e-6)
    ballistic = DynamicsModel(ModelConfig(architecture=architecture, prior="ballistic"))
    predicted = ballistic(x, q, ids)[0]
    expected = REFERENCE_PREDICTORS["constant velocity + gravity"](x, q, ids, 1)[0][0]
    # GS-Dynamics* lifts its control particles (4 cm voxel means), which lie above an object's lowest
    # Gaussian: a resting object may sink by up to one frame's gravity.
    lift_error = 1e-5 if architecture == "warpgs" else GRAVITY_PER_FRAME2 + 1e-4
    assert torch.allclose(predicted, expected, atol=lift_error)
    # The falling cube gains g / FPS^2, the resting one is lifted back onto the table, the sliding one slides on.
    assert float((predicted - x[2])[:40, 2].mean().detach()) == pytest.approx(-0.02 - GRAVITY_PER_FRAME2, abs=1e-5)
    assert float((predicted - x[2])[40:80].abs().max().detach()) < lift_error
    assert float((predicted - x[2])[80:, 0].mean().detach()) == pytest.approx(0.01, abs=1e-6)
    none = DynamicsModel(ModelConfig(architecture=architecture))
    assert float((none(x, q, ids)[0] - x[2]).abs().max().detach()) > 1e-4  # the paper's model starts anywhere


def _rolling_ball(turn_deg: float, step: float, n: int = 2000):
    """Three frames (3, n, 3) of a ball of radius 3.5 cm on the table rolling along x, turning ``turn_deg``
    a frame about y, and the true next frame (n, 3); half its points form a second, resting ball."""
    rng = np.random.default_rng(3)
    p = rng.normal(size=(n, 3))
    p = 0.035 * p / np.linalg.norm(p, axis=1, keepdims=True)
    p -= p.mean(0)
    ids = np.arange(n) >= n // 2

    def frame(k):
        a = np.radians(turn_deg) * k
        turn = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        moved = p @ turn.T + [step * k, 0, 0.035]  # centre at the radius: touching the table
        rest = p + [0.3, 0, 0.035]
        return np.where(ids[:, None], rest, moved)
    x = torch.tensor(np.stack([frame(k) for k in range(3)]), dtype=torch.float32)
    return x, torch.tensor(frame(3), dtype=torch.float32), torch.from_numpy(ids.astype(np.int64))


@pytest.mark.parametrize("architecture", ["warpgs", "gs_dynamics"])
def test_the_rigid_prior_keeps_a_rolling_ball_turning(architecture):
    """A ball rolling 5 cm a frame turns ~80 degrees a frame: "ballistic" extrapolates every point along its
    chord (cm off), "rigid" repeats the object's last motion (exact but for gravity, which the table takes)."""
    x, truth, ids = _rolling_ball(turn_deg=np.degrees(0.05 / 0.035), step=0.05)
    q = torch.zeros(len(ids), 4)
    q[:, 0] = 1
    rigid = DynamicsModel(ModelConfig(architecture=architecture, prior="rigid"))(x, q, ids)[0]
    ballistic = DynamicsModel(ModelConfig(architecture=architecture, prior="ballistic"))(x, q, ids)[0]
    rolling = ids == 0
    assert float((ballistic - truth)[rolling].norm(dim=1).mean().detach()) > 0.02  # 2.5 cm after the pose fit
    # Off by the lift's sub-mm (the lowest sampled point is not exactly on the table); GS-Dynamics* turns its
    # control particles, voxel means, which are not the same material points from frame to frame (~4 mm).
    assert float((rigid - truth).norm(dim=1).max().detach()) < (1e-3 if architecture == "warpgs" else 6e-3)
    with pytest.raises(ValueError, match="prior"):
        ModelConfig(prior="rigid", parameterisation="acceleration")


@pytest.mark.parametrize("architecture", ["warpgs", "gs_dynamics"])
def test_the_contact_slip_tells_a_rolling_ball_from_a_sliding_one(architecture):
    """The velocity at the table below the centre: ~0 for a ball rolling 5 cm a frame (80 degrees a frame)
    and for a resting one, 5 cm a frame for the same ball sliding without turning; finite gradients at
    a turn of 0; the network's inputs carry it."""
    rolling, _, ids = _rolling_ball(turn_deg=np.degrees(0.05 / 0.035), step=0.05)
    sliding, _, _ = _rolling_ball(turn_deg=0.0, step=0.05)
    assert float(contact_slip(rolling[1], rolling[2], ids, 2).norm(dim=1).max()) < 1e-3  # 2 % of its speed
    slide = contact_slip(sliding[1], sliding[2], ids, 2)
    assert torch.allclose(slide, torch.tensor([[0.05, 0.0, 0.0], [0.0, 0.0, 0.0]]), atol=1e-5)
    x = sliding.clone().requires_grad_(True)
    contact_slip(x[1], x[2], ids, 2).square().sum().backward()
    assert bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().max()) > 0
    cfg = ModelConfig(architecture=architecture, prior="rigid", contact_slip=True)
    features = input_features(sliding, cfg, ids, 2)
    assert features.shape == (len(ids), input_width(cfg)) == (len(ids), 11)
    assert float(features[ids == 0, 8].mean()) == pytest.approx(0.05 / cfg.velocity_scale, abs=1e-3)
    q = torch.zeros(len(ids), 4)
    q[:, 0] = 1
    # An untrained model is its prior, with or without the extra inputs.
    with_slip = DynamicsModel(cfg)(rolling, q, ids)[0]
    without = DynamicsModel(ModelConfig(architecture=architecture, prior="rigid"))(rolling, q, ids)[0]
    assert torch.allclose(with_slip, without, atol=1e-6)


@pytest.mark.parametrize("prior", ["rigid", "ballistic"])
def test_the_prior_friction_slows_what_slides_on_the_table_and_nothing_else(prior):
    """mu g a frame off a ball sliding on the table, none off the same ball rolling, resting or in the air,
    and never more than its slip (friction stops a slow slide, it does not reverse it); "rigid" also spins
    a round body up by (5 / 2) mu g / r a frame, as friction spins a solid ball."""
    mu = 0.3
    rolling, _, ids = _rolling_ball(turn_deg=np.degrees(0.05 / 0.035), step=0.05)
    sliding, _, _ = _rolling_ball(turn_deg=0.0, step=0.05)
    creeping, _, _ = _rolling_ball(turn_deg=0.0, step=0.001)
    ball = ids == 0

    def centre_dx(x, friction):  # the sphere's centre: the points' centroid turns with a spun-up ball
        return float(sphere_fit(prior_step(prior, x[1], x[2], ids, 2, friction), ids, 2)[1][0, 0]
                     - sphere_fit(x[2], ids, 2)[1][0, 0])
    assert centre_dx(sliding, mu) == pytest.approx(centre_dx(sliding, 0.0) - mu * GRAVITY_PER_FRAME2, abs=1e-5)
    # 1 mm a frame of slip, less than a frame of friction takes: a sliding body stops, a ball rolls on at 5 / 7
    # of its speed; neither reverses.
    assert centre_dx(creeping, mu) == pytest.approx(0.001 * 5 / 7 if prior == "rigid" else 0.0, abs=2e-5)
    if prior == "rigid":  # "ballistic" moves a rolling ball's points along chords, whatever the friction
        # Rolls on at 5 cm a frame (to 0.5 mm: _rolling_ball turns its points about their centroid, which
        # sampling puts ~0.5 mm off the sphere's centre).
        assert centre_dx(rolling, mu) == pytest.approx(0.05, abs=5e-4)
        # The sliding ball starts turning about +y (rolling towards +x), by (5/2) mu g / r.
        R, _ = ops.fit_rigid(sliding[2][ball], prior_step(prior, sliding[1], sliding[2], ids, 2, mu)[ball],
                             torch.zeros(int(ball.sum()), dtype=torch.int64), 1)
        turn = float(torch.atan2(R[0, 0, 2], R[0, 0, 0]))
        assert turn == pytest.approx(2.5 * mu * GRAVITY_PER_FRAME2 / 0.035, rel=0.02)
    resting = (prior_step(prior, sliding[1], sliding[2], ids, 2, mu) - sliding[2])[~ball, :2]
    assert float(resting.abs().max()) < 1e-5
    flying = sliding + torch.tensor([0.0, 0.0, CONTACT_HEIGHT + 0.01])  # above the table: no friction
    assert centre_dx(flying, mu) == pytest.approx(centre_dx(flying, 0.0), abs=1e-6)
    x = sliding.clone().requires_grad_(True)
    prior_step(prior, x[1], x[2], ids, 2, mu).square().sum().backward()
    assert bool(torch.isfinite(x.grad).all())
    with pytest.raises(ValueError, match="friction"):
        prior_step(prior, x[1], x[2], ids, 2, -0.1)
    # An untrained model with the option is its prior with friction.
    q = torch.zeros(len(ids), 4)
    q[:, 0] = 1
    predicted = DynamicsModel(ModelConfig(prior=prior, prior_friction=mu))(sliding, q, ids)[0]
    torch.testing.assert_close(predicted, prior_step(prior, sliding[1], sliding[2], ids, 2, mu), atol=1e-5, rtol=0)
    for bad in (-0.1, 3.0, True, "0.3"):
        with pytest.raises(ValueError, match="prior_friction"):
            ModelConfig(prior=prior, prior_friction=bad)
    with pytest.raises(ValueError, match="prior_friction"):
        ModelConfig(prior="still", prior_friction=mu)


def test_with_friction_the_rigid_prior_turns_a_half_seen_ball_about_its_centre():
    """Gaussians on a ball's top only (what the views see): their centroid circles the centre as it rolls,
    and turning about the centroid lands 6 mm off a frame at 5 cm a frame; turning about the
    fitted sphere's centre is exact. A cube and a pin-like cylinder are not round."""
    x, truth, ids = _rolling_ball(turn_deg=np.degrees(0.05 / 0.035), step=0.05)
    upper = (ids == 1) | (x[0, :, 2] > 0.03)  # the rolling ball's points above 5 mm under its centre
    x, truth, ids = x[:, upper], truth[upper], ids[upper]
    frictionless = prior_step("rigid", x[1], x[2], ids, 2)
    with_friction = prior_step("rigid", x[1], x[2], ids, 2, 0.3)
    rolling = ids == 0
    assert float((frictionless - truth)[rolling].norm(dim=1).mean()) > 0.005
    assert float((with_friction - truth)[rolling].norm(dim=1).max()) < 1e-3
    radius, _ = sphere_fit(x[2], ids, 2)
    assert radius.tolist() == pytest.approx([0.035, 0.035], rel=1e-3)
    gen = torch.Generator().manual_seed(0)
    p = torch.rand(600, 3, generator=gen) - 0.5
    face = torch.randint(0, 3, (600,), generator=gen)
    p[torch.arange(600), face] = torch.sign(p[torch.arange(600), face]) * 0.5
    angle = torch.rand(600, generator=gen) * 2 * np.pi
    cylinder = torch.stack([0.01 * torch.cos(angle), 0.01 * torch.sin(angle), 0.1 * torch.rand(600, generator=gen)], 1)
    shapes = torch.cat([0.08 * p, cylinder])
    assert sphere_fit(shapes, torch.arange(1200) // 600, 2)[0].tolist() == [0.0, 0.0]


def test_priors_learn_corrections_and_are_checked():
    model = DynamicsModel(ModelConfig(prior="ballistic"))
    x, ids = _window()
    q = torch.zeros(len(ids), 4)
    q[:, 0] = 1
    loss = (model(x, q, ids)[0] - x[2]).square().sum()
    loss.backward()
    assert float(model.net.head[-1].weight.grad.abs().sum()) > 0  # the zero correction still gets gradients
    with pytest.raises(ValueError, match="prior"):
        ModelConfig(prior="gravity")
    with pytest.raises(ValueError, match="parameterisation 'velocity'"):
        ModelConfig(prior="still", parameterisation="acceleration")
    assert ModelConfig.from_dict({k: v for k, v in ModelConfig().to_dict().items() if k != "prior"}).prior == "none"
