"""Plumbing: atomic writes, argument checks, conventions (FPS, gravity, SH_C0), devices and ranks,
typed configs, and the torch <-> Warp bridge. Imports nothing else of warpgs."""
