"""The browser rollout viewer: python -m warpgs.view --run RUN_DIR."""

from .frames import decode_rollout, encode_rollout
from .server import RunData, make_server

__all__ = ["RunData", "decode_rollout", "encode_rollout", "make_server"]
