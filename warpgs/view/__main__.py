"""python -m warpgs.view --run RUN_DIR [--scene NAME] [--port N]: watch a run's test rollouts in the browser.

Serves a local page (127.0.0.1 only) that plays each test scene's predicted rollout
beside its ground truth (the pseudo-label trajectories) as 3D Gaussian splats
rendered with WebGL: play / pause / scrub, orbit and zoom, colour by object or by
true colour, prediction / ground truth / both overlaid, the input camera images of
the current frame, and the scene's PSNR curve over the rollout (from eval.json).
"""

from __future__ import annotations

import argparse
import webbrowser
from pathlib import Path

from ..utils.cli import add_debug_flag, one_line_errors
from .server import RunData, make_server


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m warpgs.view", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a run folder written by python -m warpgs.train")
    p.add_argument("--scene", default=None, help="test scene to open first (default: the first)")
    p.add_argument("--data", type=Path, default=None, help="dataset root (default: the run's)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--no-browser", action="store_true", help="do not open a browser tab")
    add_debug_flag(p)
    a = p.parse_args(argv)
    with one_line_errors(p, a.debug):
        if not 0 <= a.port <= 65535:
            raise ValueError(f"--port: expected a port in 0..65535, got {a.port}")
        data = RunData(a.run, a.data)
        if a.scene is not None and a.scene not in {n for _, n in data.scenes}:
            raise ValueError(f"--scene: {a.scene!r} is not a test scene of this run")
        try:
            server = make_server(data, a.port)
        except OSError as e:  # the port is taken, or not ours to bind
            raise OSError(f"--port: cannot listen on 127.0.0.1:{a.port} ({e.strerror or e})") from e
    url = f"http://127.0.0.1:{server.server_address[1]}/" + (f"#{a.scene}" if a.scene else "")
    print(f"warpgs viewer for {a.run} at {url} (Ctrl-C to stop)")
    if not a.no_browser:
        webbrowser.open(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


if __name__ == "__main__":
    main()
