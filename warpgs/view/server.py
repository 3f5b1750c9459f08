"""The viewer's local HTTP server: static files and a small API over one run folder (127.0.0.1 only).

    GET /                                   the page (static/index.html)
    GET /static/<file>                      bundled front-end files shipped in the package
    GET /api/scenes                         [{scenario, name, frames, gaussians, objects, cameras}]
    GET /api/scene/<scenario>/<name>/meta   cameras, object colours, per-frame metric curves (from eval.json)
    GET /api/scene/<scenario>/<name>/<kind>.bin   kind = pred | gt: the rollout in frames.py's format
    GET /api/scene/<scenario>/<name>/image/<camera>/<frame>.png   the input camera image of a frame

Errors are JSON ``{"error": message}``: 404 for what does not exist, 500 for a failure
while answering, 403 for a request whose ``Host`` header names another host than the
server's own address (a DNS-rebinding page in the browser would send its own name), and
http.server's own 4xx / 5xx (bad request lines, other methods) too. A connection idle for
``REQUEST_TIMEOUT_S`` is closed, so idle clients do not hold the server's threads.
"""

from __future__ import annotations

import functools
import json
import re
import sys
import threading
import traceback
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import unquote, urlparse

import torch

from ..data import Scene, scene_folders
from ..eval import read_run_config
from ..export import Rollout
from ..model import DynamicsModel
from .frames import encode_rollout

__all__ = ["RunData", "make_server", "REQUEST_TIMEOUT_S"]

REQUEST_TIMEOUT_S = 30.0  # [s] a connection's socket reads and writes; an idle one is closed after this
_HOST = "127.0.0.1"

_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css",
          ".png": "image/png", ".json": "application/json", ".bin": "application/octet-stream"}


class RunData:
    """A run folder's test scenes, its model's rollouts (computed on first request, cached) and its metrics."""

    def __init__(self, run_dir: Path, data_root: Path | None = None, cache: int = 4):
        self.run_dir = Path(run_dir)
        self.config = read_run_config(self.run_dir)
        if not (self.run_dir / "model.pt").is_file():
            raise ValueError(f"run: {self.run_dir} has no model.pt (has training finished?)")
        root = Path(data_root or self.config["data"])
        self.scenes: dict[tuple[str, str], Scene] = {}
        for scenario in self.config["scenarios"]:
            folder = root / scenario / "test"
            for path in scene_folders(folder):
                self.scenes[(scenario, path.name)] = Scene(path)
        if not self.scenes:
            raise ValueError(f"run: no test scenes under {root}/<{','.join(self.config['scenarios'])}>/test")
        self.model = DynamicsModel.load(self.run_dir / "model.pt").eval()
        self.evaluation = json.loads((self.run_dir / "eval.json").read_text()) \
            if (self.run_dir / "eval.json").is_file() else {}
        self._lock = threading.Lock()
        self._rollout = functools.lru_cache(maxsize=cache)(self._compute)

    def scene(self, scenario: str, name: str) -> Scene:
        try:
            return self.scenes[(scenario, name)]
        except KeyError:
            raise KeyError(f"no test scene {scenario}/{name}") from None

    def _compute(self, scenario: str, name: str, kind: str) -> bytes:
        scene = self.scene(scenario, name)
        if kind == "pred":
            return encode_rollout(Rollout.predict(self.model, scene, self.config.get("id_mode", "vote")))
        g = scene.gaussians(0, self.config.get("id_mode", "vote"))
        x, q = scene.moved(g, 0, range(scene.num_frames))
        return encode_rollout(Rollout(g, x, q, scene.cameras, "gt", input_frames=3))

    def rollout(self, scenario: str, name: str, kind: str) -> bytes:
        if kind not in ("pred", "gt"):
            raise KeyError(f"kind: expected pred or gt, got {kind!r}")
        with self._lock, torch.no_grad():
            return self._rollout(scenario, name, kind)

    def listing(self) -> list[dict]:
        return [{"scenario": s, "name": n, "frames": sc.num_frames, "objects": sc.num_objects,
                 "cameras": list(sc.cameras.names)} for (s, n), sc in self.scenes.items()]

    def meta(self, scenario: str, name: str) -> dict:
        scene = self.scene(scenario, name)
        cams = scene.cameras
        curves = {}
        rows = self.evaluation.get(scenario, {})
        index = [n for (s, n) in self.scenes if s == scenario].index(name)
        for method, metrics in rows.items():
            per_scene = metrics.get("psnr_per_frame")
            if per_scene and index < len(per_scene):
                curves[method] = per_scene[index]
        return {"scenario": scenario, "name": name, "frames": scene.num_frames, "input_frames": 3,
                "width": cams.width, "height": cams.height, "cameras": list(cams.names),
                "K": cams.K.tolist(), "w2c": cams.w2c.tolist(),
                "object_colours": scene.object_colours.tolist(), "psnr_per_frame": curves}

    def image(self, scenario: str, name: str, camera: str, frame: int) -> Path:
        scene = self.scene(scenario, name)
        if camera not in scene.cameras.names:
            raise KeyError(f"camera: {camera!r} is not one of {list(scene.cameras.names)}")
        files = scene.rgb_files[list(scene.cameras.names).index(camera)]
        if not 0 <= frame < len(files):
            raise KeyError(f"frame: {frame} outside 0..{len(files) - 1}")
        return files[frame]


def _static_file(name: str) -> bytes | None:
    """A file of the bundled front end, or None (names with separators are refused)."""
    if not name or "/" in name or "\\" in name or name.startswith("."):
        return None
    item = resources.files("warpgs.view") / "static" / name
    return item.read_bytes() if item.is_file() else None


def make_server(data: RunData, port: int = 8765, timeout: float = REQUEST_TIMEOUT_S) -> ThreadingHTTPServer:
    """The viewer's server on 127.0.0.1:``port`` (0: any free port); call ``serve_forever()``.

    ``timeout`` [s]: how long a connection may wait on its client, for each read or write.
    """

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, fmt, *args):  # quiet: one line per request is noise in a terminal
            pass

        def _send(self, body: bytes, content_type: str, status=HTTPStatus.OK) -> None:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _error(self, status: HTTPStatus, message: str) -> None:
            self._send(json.dumps({"error": message}).encode(), _TYPES[".json"], status)

        def send_error(self, code, message=None, explain=None):  # http.server's own errors, as JSON too
            self.close_connection = True
            self._error(HTTPStatus(code), message or HTTPStatus(code).phrase)

        def _host_allowed(self) -> bool:
            port = self.server.server_address[1]
            return self.headers.get("Host", "").lower() in {f"{_HOST}:{port}", f"localhost:{port}"}

        def do_GET(self):  # noqa: N802  (http.server's name)
            if not self._host_allowed():
                return self._error(HTTPStatus.FORBIDDEN, f"Host {self.headers.get('Host')!r} is not this server's "
                                                         f"address {_HOST}:{self.server.server_address[1]}")
            try:
                self._route([unquote(p) for p in urlparse(self.path).path.split("/") if p])
            except KeyError as e:
                self._error(HTTPStatus.NOT_FOUND, str(e.args[0]) if e.args else "not found")
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                self.close_connection = True  # the client went away: nobody to answer
            except Exception as e:  # noqa: BLE001  (any failure answers 500 rather than dropping the connection)
                traceback.print_exc(file=sys.stderr)
                self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"{type(e).__name__}: {e}")

        def _route(self, parts: list[str]) -> None:
            if not parts:
                body = _static_file("index.html")
                return self._send(body, _TYPES[".html"]) if body else self._error(HTTPStatus.NOT_FOUND, "no page")
            if parts[0] == "static" and len(parts) == 2:
                body = _static_file(parts[1])
                if body is None:
                    return self._error(HTTPStatus.NOT_FOUND, f"no static file {parts[1]!r}")
                return self._send(body, _TYPES.get(Path(parts[1]).suffix, "application/octet-stream"))
            if parts == ["api", "scenes"]:
                return self._send(json.dumps(data.listing()).encode(), _TYPES[".json"])
            if len(parts) == 5 and parts[:2] == ["api", "scene"] and parts[4] == "meta":
                return self._send(json.dumps(data.meta(parts[2], parts[3])).encode(), _TYPES[".json"])
            if len(parts) == 5 and parts[:2] == ["api", "scene"] and parts[4].endswith(".bin"):
                return self._send(data.rollout(parts[2], parts[3], parts[4][:-4]), _TYPES[".bin"])
            if len(parts) == 7 and parts[:2] == ["api", "scene"] and parts[4] == "image" \
                    and re.fullmatch(r"[0-9]{1,9}\.png", parts[6]):
                path = data.image(parts[2], parts[3], parts[5], int(parts[6][:-4]))
                return self._send(path.read_bytes(), _TYPES[".png"])
            return self._error(HTTPStatus.NOT_FOUND, f"no route {self.path!r}")

    Handler.timeout = timeout  # socketserver sets it on each connection's socket
    return ThreadingHTTPServer((_HOST, port), Handler)
