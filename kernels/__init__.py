"""Warp kernels of warpgs (installed as ``warpgs.kernels``).

Kernels know nothing about training; ``warpgs`` composes them through the
torch bridge and launches them by parameter name (``launch.py``). ``reference.py``
holds the pure-torch twins the tests compare to.
"""
