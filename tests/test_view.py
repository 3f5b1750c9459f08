"""The browser viewer: binary frame format, the 127.0.0.1 server and its API, the bundled front end."""

import contextlib
import http.client
import json
import shutil
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import FIXTURE_ROOT, make_fixture_run

import warpgs as wg
from warpgs.view import RunData, decode_rollout, encode_rollout, make_server

FRONTEND = Path(wg.__file__).parent / "view" / "frontend"
STATIC = Path(wg.__file__).parent / "view" / "static"


def _rollout(frames=4, n=30):
    from conftest import random_gaussians

    g = random_gaussians(n, object_ids="hard")
    x = g.means + 0.01 * torch.arange(frames, dtype=torch.float32)[:, None, None]
    return wg.Rollout(g, x, g.quats.expand(frames, -1, -1), name="r")


def test_frame_format_round_trip():
    r = _rollout()
    d = decode_rollout(encode_rollout(r))
    assert (d["frames"], d["gaussians"], d["objects"]) == (4, 30, 3)
    np.testing.assert_allclose(d["position"].astype(np.float32), r.positions.numpy(), atol=2e-4)
    unit = torch.nn.functional.normalize(r.quats, dim=-1).numpy()
    np.testing.assert_allclose(d["rotation"].astype(np.float32), unit, atol=1e-3)
    np.testing.assert_allclose(d["scale"].astype(np.float32), r.gaussians.scales.numpy(), rtol=1e-3)
    assert np.array_equal(d["object"], r.gaussians.object_ids.numpy())
    with pytest.raises(ValueError, match="header says"):
        decode_rollout(encode_rollout(r)[:-2])
    with pytest.raises(ValueError, match="not a version-1"):
        decode_rollout(b"XXXX" + encode_rollout(r)[4:])


@contextlib.contextmanager
def serving(run):
    """The viewer's server for ``run`` on a free loopback port, in a background thread."""
    with _serving_data(RunData(run)) as server:
        yield server


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    run = make_fixture_run(tmp_path_factory.mktemp("run"),
                           {"bowling": {"warpgs (trained)": {"psnr_per_frame": [[20.0] * 20]}}})
    with serving(run) as server:
        yield server


def _get(server, path):
    url = f"http://127.0.0.1:{server.server_address[1]}{path}"
    with urllib.request.urlopen(url, timeout=300) as response:
        return response.status, response.headers["Content-Type"], response.read()


def test_server_binds_localhost_and_serves_the_page(served):
    assert served.server_address[0] == "127.0.0.1"
    status, kind, page = _get(served, "/")
    assert status == 200 and kind.startswith("text/html") and b"/static/viewer.js" in page
    assert b"http://" not in page and b"https://" not in page  # nothing from a CDN at run time
    status, kind, bundle = _get(served, "/static/viewer.js")
    assert kind.startswith("text/javascript") and b"WGSF" in bundle and b"webgl2" in bundle


def test_api_serves_scenes_rollouts_images_and_metrics(served):
    scenes = json.loads(_get(served, "/api/scenes")[2])
    assert scenes == [{"scenario": "bowling", "name": "scene_00000", "frames": 23, "objects": 5,
                       "cameras": ["cam0", "cam1", "cam2", "cam3"]}]
    meta = json.loads(_get(served, "/api/scene/bowling/scene_00000/meta")[2])
    assert meta["frames"] == 23 and meta["psnr_per_frame"] == {"warpgs (trained)": [20.0] * 20}
    assert np.array(meta["K"]).shape == (4, 3, 3)
    pred = decode_rollout(_get(served, "/api/scene/bowling/scene_00000/pred.bin")[2])
    gt = decode_rollout(_get(served, "/api/scene/bowling/scene_00000/gt.bin")[2])
    assert pred["frames"] == gt["frames"] == 23 and pred["gaussians"] == gt["gaussians"]
    # the three input frames are shared; the ground truth is the data's own trajectory
    np.testing.assert_array_equal(pred["position"][:3], gt["position"][:3])
    scene = wg.data.Scene(FIXTURE_ROOT / "bowling" / "test" / "scene_00000")
    g = scene.gaussians(0)
    x, _ = scene.moved(g, 0, range(23))
    np.testing.assert_allclose(gt["position"].astype(np.float32), x.numpy(), atol=5e-4)
    _, kind, png = _get(served, "/api/scene/bowling/scene_00000/image/cam2/7.png")
    assert kind == "image/png" and png == scene.rgb_files[2][7].read_bytes()


@pytest.mark.parametrize("path", ["/static/../../etc/passwd", "/static/..%2F..%2Fetc%2Fpasswd", "/api/scene/x/y/meta",
                                  "/api/scene/bowling/scene_00000/other.bin", "/nothing",
                                  "/api/scene/bowling/scene_00000/image/cam9/1.png",
                                  "/api/scene/bowling/scene_00000/image/cam0/999.png"])
def test_bad_paths_are_404(served, path):
    with pytest.raises(urllib.error.HTTPError) as info:
        _get(served, path)
    assert info.value.code == 404


def test_run_folder_errors(tmp_path):
    with pytest.raises(ValueError, match="config.json"):
        RunData(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"data": str(FIXTURE_ROOT), "scenarios": ["bowling"]}))
    with pytest.raises(ValueError, match="model.pt"):
        RunData(tmp_path)


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_front_end_decoder_reads_what_python_writes(tmp_path):
    r = _rollout()
    data = encode_rollout(r)
    (tmp_path / "r.bin").write_bytes(data)
    d = decode_rollout(data)
    (tmp_path / "r.bin.json").write_text(json.dumps({
        "frames": 4, "gaussians": 30, "object": d["object"].tolist(),
        "last_position": d["position"][-1].astype(np.float64).reshape(-1).tolist(),
        "first_rotation": d["rotation"][0].astype(np.float64).reshape(-1).tolist()}))
    done = subprocess.run(["node", "--test", "test/"], cwd=FRONTEND, capture_output=True, text=True, timeout=120,
                          env={"PATH": "/usr/bin:/bin:/usr/local/bin", "WARPGS_ROLLOUT_BIN": str(tmp_path / "r.bin")})
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "# pass 3" in done.stdout


class _FailingData:
    """Stands in for RunData: each API call fails the way a damaged run or scene would."""

    def listing(self):
        return [{"name": "scene_00000"}]

    def meta(self, scenario, name):
        raise ValueError(f"{scenario}/{name}/camera_meta.json: 'k' is not a 3x3 matrix")

    def rollout(self, scenario, name, kind):
        raise RuntimeError("the model's step failed")

    def image(self, scenario, name, camera, frame):
        raise KeyError(f"frame: {frame} outside 0..22")


@contextlib.contextmanager
def _serving_data(data, **options):
    """The viewer's server for ``data`` (a RunData or a stand-in) on a free loopback port, in a background thread."""
    server = make_server(data, port=0, **options)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()


def _request(server, path, method="GET", host=None):
    """(status, JSON body) of a request, with ``host`` as its Host header (default: the server's address)."""
    port = server.server_address[1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.putrequest(method, path, skip_host=True)
        conn.putheader("Host", host or f"127.0.0.1:{port}")
        conn.endheaders()
        response = conn.getresponse()
        assert response.getheader("Content-Type") == "application/json" or response.status == 200
        body = response.read()
        return response.status, json.loads(body) if response.getheader("Content-Type") == "application/json" else body
    finally:
        conn.close()


@pytest.mark.parametrize("path, method, status, message", [
    ("/api/scene/bowling/scene_00000/meta", "GET", 500, "ValueError: bowling/scene_00000/camera_meta.json"),
    ("/api/scene/bowling/scene_00000/pred.bin", "GET", 500, "RuntimeError: the model's step failed"),
    ("/api/scene/bowling/scene_00000/image/cam0/7.png", "GET", 404, "frame: 7 outside 0..22"),
    ("/api/scene/bowling/scene_00000/image/cam0/%C2%B2.png", "GET", 404, "no route"),  # "²": isdigit(), not int()
    ("/api/scenes", "POST", 501, "Unsupported method ('POST')"),
])
def test_every_error_is_a_json_response(path, method, status, message):
    """A failing handler (or http.server itself) answers with a JSON error, never a dropped connection."""
    with _serving_data(_FailingData()) as server:
        code, body = _request(server, path, method)
    assert code == status and message in body["error"]


@pytest.mark.parametrize("host, status", [("127.0.0.1:{port}", 200), ("localhost:{port}", 200),
                                          ("LOCALHOST:{port}", 200), ("evil.example:{port}", 403),
                                          ("127.0.0.1:1", 403), ("127.0.0.1", 403), ("", 403)])
def test_host_header_must_name_this_server(host, status):
    """A DNS-rebinding page reaches 127.0.0.1 under its own name: its Host header gives it away."""
    with _serving_data(_FailingData()) as server:
        port = server.server_address[1]
        code, body = _request(server, "/api/scenes", host=host.format(port=port) or " ")
    assert code == status
    if status == 403:
        assert "is not this server's address" in body["error"]


def test_idle_connections_are_closed():
    """A client that connects and sends nothing holds its thread only until the timeout."""
    with _serving_data(_FailingData(), timeout=0.3) as server:
        with socket.create_connection(("127.0.0.1", server.server_address[1]), timeout=10) as idle:
            start = time.monotonic()
            assert idle.recv(1) == b""  # closed by the server
            assert time.monotonic() - start < 5
