"""PNG reading that checks an image's dimensions before decoding it, and PNG writing.

A PNG of 30000 x 30000 pixels compresses to under 1 MB and decodes to gigabytes.
:func:`png_size` reads the width and height from the file's IHDR chunk (its first
33 bytes) and :func:`read_png` decodes only an image of the size the caller
expects (the cameras' resolution), at most ``MAX_IMAGE_PIXELS`` pixels.
:func:`write_png` writes one, making its folder.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

__all__ = ["png_size", "read_png", "write_png", "MAX_IMAGE_PIXELS"]

MAX_IMAGE_PIXELS = 1 << 26  # width x height of any image read (8192 x 8192; the cameras are far smaller)
_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# length, b"IHDR", width, height, depth, colour, compression, filter, interlace, CRC
_IHDR = struct.Struct(">I4sIIBBBBBI")


def _size_from_header(path: Path, head: bytes) -> tuple[int, int]:
    if not head.startswith(_SIGNATURE):
        raise ValueError(f"{path}: not a PNG file (no PNG signature)")
    if len(head) < len(_SIGNATURE) + _IHDR.size:
        raise ValueError(f"{path}: truncated PNG (no complete IHDR header)")
    length, kind, width, height, *_, crc = _IHDR.unpack_from(head, len(_SIGNATURE))
    chunk = head[len(_SIGNATURE) + 4:len(_SIGNATURE) + 8 + length]
    if length != 13 or kind != b"IHDR" or zlib.crc32(chunk) != crc:
        raise ValueError(f"{path}: damaged PNG (its first chunk is not a valid IHDR)")
    if not (1 <= width < 1 << 31 and 1 <= height < 1 << 31):
        raise ValueError(f"{path}: PNG header gives an invalid size {width}x{height}")
    return width, height


def png_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of a PNG from its header, without decoding; ValueError naming the file otherwise."""
    path = Path(path)
    with open(path, "rb") as f:
        return _size_from_header(path, f.read(len(_SIGNATURE) + _IHDR.size))


def read_png(path: str | os.PathLike, size: tuple[int, int], flags: int = cv2.IMREAD_UNCHANGED,
             dtype=None) -> np.ndarray:
    """A PNG of ``size`` (width, height), decoded with cv2 ``flags``, optionally of one ``dtype``.

    The size comes from the file's header and is checked (against ``size`` and
    ``MAX_IMAGE_PIXELS``) before anything is decoded; ValueError naming the file otherwise.
    """
    path = Path(path)
    data = path.read_bytes()  # one read: the header checked is the one decoded
    width, height = _size_from_header(path, data)
    if (width, height) != tuple(size):
        raise ValueError(f"{path}: image is {width}x{height}, the cameras are {size[0]}x{size[1]}")
    if width * height > MAX_IMAGE_PIXELS:  # the cameras' own size may come from a hostile file
        raise ValueError(f"{path}: image is {width}x{height}, over MAX_IMAGE_PIXELS = {MAX_IMAGE_PIXELS} pixels")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    if (image.shape[1], image.shape[0]) != (width, height):
        raise ValueError(f"{path}: decoded as {image.shape[1]}x{image.shape[0]}, its header says {width}x{height}")
    if dtype is not None and image.dtype != dtype:
        raise ValueError(f"{path}: image has dtype {image.dtype}, expected {np.dtype(dtype)}")
    return image


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write ``image`` (cv2's channel order: BGR, or one channel; uint8 or uint16) as a PNG at ``path``,
    making its folder; OSError naming the file where cv2 cannot write it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: could not write image")
