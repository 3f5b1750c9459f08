"""The simulated dataset: physically plausible, deterministic, consistent with its own images, readable."""

import numpy as np
import pytest
import torch

import warpgs as wg
from warpgs.data import SceneDataset
from warpgs.data.generate import generate_dataset


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    for scenario in ("bowling", "cube_stacks"):
        generate_dataset(root, scenario, "test", scenes=1, seed=3, width=160, height=120, num_frames=12,
                         gaussians_per_object=500, progress=False)
    return root


def _lowest_point(kind, extent, pose):
    """Lowest world z of an object at a pose [m]."""
    if kind == "cube":
        corners = (np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * extent[0] / 2)
        return float((corners @ pose[:3, :3].T + pose[:3, 3])[:, 2].min())
    if kind == "ball":
        return float(pose[2, 3] - extent[0] / 2)
    r, hh = extent[0] / 2, extent[2] / 2 - extent[0] / 2
    ends = np.array([[0, 0, -hh], [0, 0, hh]]) @ pose[:3, :3].T + pose[:3, 3]
    return float(ends[:, 2].min() - r)


@pytest.mark.parametrize("scenario", ["bowling", "cube_stacks"])
def test_physics_is_plausible(sim_root, scenario):
    scene = SceneDataset(sim_root, scenario, "test").scenes[0]
    gt = scene.ground_truth()
    poses, kinds, extents = gt["poses"], gt["kinds"], gt["extents"]
    assert np.isfinite(poses).all() and np.abs(poses[:, :, :3, 3]).max() < 2.0  # nothing explodes
    lowest = min(_lowest_point(k, e, p) for f in range(len(poses)) for k, e, p in zip(kinds, extents, poses[f]))
    assert lowest >= -0.005, f"an object sinks {-lowest * 1000:.1f} mm into the table"
    moved = np.linalg.norm(poses[-1, :, :3, 3] - poses[0, :, :3, 3], axis=1)
    assert moved.max() > 0.05  # the push / throw really moves things
    if scenario == "bowling":
        tilt = np.degrees(np.arccos(np.clip(poses[-1, 1:, 2, 2], -1, 1)))
        assert (tilt > 45).any(), "no pin toppled"
    else:
        drop = poses[0, :, 2, 3] - poses[-1, :, 2, 3]
        assert (drop > extents[:, 0] / 2).sum() >= len(drop) // 2, "the tower did not collapse"


def test_generation_is_deterministic(sim_root, tmp_path):
    generate_dataset(tmp_path, "bowling", "test", scenes=1, seed=3, width=160, height=120, num_frames=12,
                     gaussians_per_object=500, progress=False)
    a = SceneDataset(sim_root, "bowling", "test").scenes[0].ground_truth()["poses"]
    b = SceneDataset(tmp_path, "bowling", "test").scenes[0].ground_truth()["poses"]
    assert np.array_equal(a, b)


@pytest.mark.parametrize("scenario", ["bowling", "cube_stacks"])
def test_images_masks_depth_and_gaussians_agree(sim_root, scenario):
    ds = SceneDataset(sim_root, scenario, "test")
    scene = ds.scenes[0]
    assert len(ds) == 12 - 3 + 1 and scene.num_frames == 15
    s = ds[2]
    labels, images = s.labels[0], s.images[0]
    assert bool((images[labels == 0] == 0).all())  # rgb is foreground-masked
    g = s.gaussians.replace(means=s.positions[3], quats=s.quats[3])
    out = wg.render(g, s.cameras)
    inside = labels > 0
    assert out.alpha[inside].mean() > 0.85 and out.alpha[~inside].mean() < 0.05
    # Depth matches the geometry: the frame's own Gaussians (sampled on the true surfaces) render to it.
    frame = s.start + 3
    own = wg.render(wg.Gaussians.load(scene.path / "gs" / str(frame) / "params_coarse.npz"), s.cameras)
    depth = scene.depth(frame)
    same = lambda a, b: a == b  # noqa: E731
    lab = scene.labels(frame)
    # Interior pixels (all 4 neighbours of the same object): a boundary pixel mixes surfaces.
    interior = (lab > 0) & same(lab, lab.roll(1, 1)) & same(lab, lab.roll(-1, 1)) & same(lab, lab.roll(1, 2)) \
        & same(lab, lab.roll(-1, 2))
    both = interior & (own.alpha > 0.5)
    assert both.sum() > 20
    assert (depth[both] - own.depth[both]).abs().median() < 0.01  # [m]
    # Pseudo-label poses are noisy estimates of the truth (a few mm), not the truth itself.
    err = np.linalg.norm(scene.poses[:, :, :3, 3] - scene.ground_truth()["poses"][:, :, :3, 3], axis=-1)
    assert 0 < err.mean() < 0.01
    assert s.gaussians.object_ids.dtype == torch.int64
