"""The scene layout's writer (warpgs.data.layout.SceneFiles) against its reader (warpgs.data.Scene)."""

import numpy as np
import pytest
import torch
from conftest import random_gaussians

import warpgs as wg
from warpgs.data import Scene, SceneFiles, colour_key, load_npz
from warpgs.data.layout import EXTRA_IMAGE_FRAMES, SEG_PALETTE


def _pose(t: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = [t, 0.0, 0.0]
    return pose


@pytest.fixture
def written(tmp_path):
    """A 2-object scene of 2 gs/ frames from video frame 40, written through SceneFiles only."""
    cams = wg.Cameras.from_rig("table4", width=16, height=12)
    files = SceneFiles(tmp_path / "scene_00000")
    first, gs_frames, h, w = 40, 2, cams.height, cams.width
    labels = np.zeros((h, w), np.int64)
    labels[2:6, 2:6], labels[6:10, 8:14] = 1, 2
    rgb = np.full((h, w, 3), 200, np.uint8)
    depth = np.full((h, w), 0.7523, np.float32)
    for v in range(first, first + gs_frames + EXTRA_IMAGE_FRAMES):
        for cam in cams.names:
            files.write_images(cam, v, rgb, labels, depth)
    files.write_cameras(cams)
    g = random_gaussians(30, object_ids="hard")
    gamma = np.zeros((30, len(cams), 2), np.float32)
    gamma[np.arange(30), :, g.object_ids.numpy() % 2] = 0.5
    files.write_gaussians(first, g, gamma, cams.names)
    files.copy_gaussians(first + 1, first)
    for i, cam in enumerate(cams.names):
        poses = {m: {first + f: _pose(0.01 * (f + m) + 0.001 * i) for f in range(gs_frames + EXTRA_IMAGE_FRAMES)}
                 for m in range(2)}
        errors = {m: {v: 0.1 * (i + 1) for v in poses[m]} for m in range(2)}
        files.write_object_poses(cam, poses, errors)
    return files, g, gamma, labels


def test_written_scene_reads_back(written):
    files, g, gamma, labels = written
    scene = Scene(files.root)
    assert scene.files == files and scene.first_frame == 40 and scene.num_gs_frames == 2
    assert scene.num_frames == 2 + EXTRA_IMAGE_FRAMES
    assert np.array_equal(scene.object_colours, SEG_PALETTE[:2])
    assert np.array_equal(scene.labels(4)[1].numpy(), labels)  # seg colours back to the labels written
    rgb = scene.images(0)[0].numpy()
    assert np.allclose(rgb[labels > 0], 200 / 255) and not rgb[labels == 0].any()  # foreground-masked
    depth = scene.depth(0)[0].numpy()
    assert np.allclose(depth[labels > 0], 0.752) and not depth[labels == 0].any()  # millimetres, background 0
    read = scene.gaussians(1)  # the copy of frame 40
    assert torch.equal(read.means, g.means) and torch.equal(read.object_ids, g.object_ids % 2)
    assert np.array_equal(load_npz(files.object_ids(41))["gaussian_ids_to_object_ids"], gamma)
    assert load_npz(files.object_ids(40))["obj_id_to_color"]["cam2"] == [(1, [255, 0, 255]), (2, [0, 255, 255])]
    # Per frame the lowest-error camera's pose (cam0's); poses are keyed by colour and video frame.
    assert np.allclose(scene.poses[3, 1, :3, 3], [0.04, 0, 0])
    table = load_npz(files.object_poses("cam1"))["obj_poses"]
    assert list(table) == [colour_key(SEG_PALETTE[0]), colour_key(SEG_PALETTE[1])]
    assert list(table[colour_key(SEG_PALETTE[1])]) == list(range(40, 45))
