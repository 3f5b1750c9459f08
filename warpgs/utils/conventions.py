"""Constants every layer agrees on, below everything (it imports nothing).

- ``FPS``: the video frame rate; one model step is one frame, so a frame is ``1 / FPS`` s.
- ``GRAVITY``: its magnitude along -z (z is up); the simulator keeps newton's default,
  which is this value (tests/test_generate.py measures a free fall against it).
- ``SH_C0``: the degree-0 real spherical harmonic; a Gaussian's base colour is
  ``SH_C0 * sh[:, 0] + 0.5``, in the renderer and in every file format alike.
"""

__all__ = ["FPS", "GRAVITY", "SH_C0"]

FPS = 30  # video frame rate [1/s]
GRAVITY = 9.81  # [m / s^2]
SH_C0 = 0.28209479177387814  # 1 / (2 sqrt(pi))
