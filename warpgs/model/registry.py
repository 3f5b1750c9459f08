"""The dynamics networks by architecture name: filled by ``warpgs.model.networks`` as it imports them.

Its own module, which imports nothing, so that ``ModelConfig`` can check an architecture name
without importing the networks (which import ``ModelConfig``).
"""

from __future__ import annotations

__all__ = ["NETWORKS", "register_network"]

NETWORKS: dict[str, type] = {}


def register_network(architecture: str):
    """Class decorator: ``ModelConfig(architecture=architecture)`` builds this network."""
    def register(cls: type) -> type:
        if architecture in NETWORKS:
            raise ValueError(f"architecture {architecture!r}: already names {NETWORKS[architecture].__name__}")
        NETWORKS[architecture] = cls
        return cls
    return register
