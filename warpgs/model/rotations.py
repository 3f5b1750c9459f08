"""Rotation helpers in torch (quaternions are w, x, y, z), differentiable."""

from __future__ import annotations

import functools

import torch

__all__ = ["matrix_to_quat", "quat_multiply", "rotation_6d_to_matrix"]


# Each op below is one linear map of its inputs' entries: a step calls them on every
# Gaussian, so they are a few matmuls instead of dozens of elementwise ops (host launches).

def _matrix_to_quat_map() -> tuple[torch.Tensor, torch.Tensor]:
    """(16, 9) weights and (16,) bias: row-major R -> the 4 branches x 4 numerators below."""
    W = torch.zeros(4, 4, 3, 3)
    b = torch.zeros(4, 4)
    sign = {0: (1, 1, 1), 1: (1, -1, -1), 2: (-1, 1, -1), 3: (-1, -1, 1)}  # t_b = 1 +- m00 +- m11 +- m22
    for branch in range(4):
        b[branch, branch] = 1
        for i in range(3):
            W[branch, branch, i, i] = sign[branch][i]
    for (a, c), (i, j) in {(0, 1): (2, 1), (0, 2): (0, 2), (0, 3): (1, 0)}.items():  # w with x, y, z
        W[a, c, i, j] = W[c, a, i, j] = 1
        W[a, c, j, i] = W[c, a, j, i] = -1
    for (a, c), (i, j) in {(1, 2): (0, 1), (1, 3): (0, 2), (2, 3): (1, 2)}.items():  # x, y, z pairs
        W[a, c, i, j] = W[c, a, i, j] = W[a, c, j, i] = W[c, a, j, i] = 1
    return W.reshape(16, 9), b.reshape(16)


def _quat_multiply_map() -> torch.Tensor:
    """(4, 16) weights: the outer product a_i b_j (row-major) -> the Hamilton product a * b."""
    W = torch.zeros(4, 4, 4)
    # component of a * b, then (i, j, sign) with i indexing a and j indexing b (w, x, y, z)
    terms = {0: ((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)), 1: ((0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)),
             2: ((0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)), 3: ((0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1))}
    for out, items in terms.items():
        for i, j, sgn in items:
            W[out, i, j] = sgn
    return W.reshape(4, 16)


_MATRIX_TO_QUAT = _matrix_to_quat_map()
_QUAT_MULTIPLY = _quat_multiply_map()


@functools.cache
def _on(device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    W, b = _MATRIX_TO_QUAT
    return W.to(device, dtype), b.to(device, dtype), _QUAT_MULTIPLY.to(device, dtype)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions w, x, y, z with w >= 0.

    Branch b of the four standard formulas has the pivot component 4 q_b^2 = t_b (1 +- the
    diagonal) and the other three from sums and differences of off-diagonal pairs, all
    scaled by 4 q_b; the branch of largest t_b (>= 1, as the t_b sum to 4) is taken and
    normalised, so the result is stable for every rotation.
    """
    W, b, _ = _on(R.device, R.dtype)
    numer = torch.nn.functional.linear(R.reshape(*R.shape[:-2], 9), W, b).unflatten(-1, (4, 4))
    best = numer.diagonal(dim1=-2, dim2=-1).argmax(-1)
    q = torch.gather(numer, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q * torch.where(q[..., :1] < 0, -1.0, 1.0)
    return q / q.norm(dim=-1, keepdim=True)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of w, x, y, z quaternions (rotation b, then a); broadcasts."""
    _, _, W = _on(a.device, a.dtype)
    outer = a[..., :, None] * b[..., None, :]
    return torch.nn.functional.linear(outer.flatten(-2), W)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) two columns -> rotation by Gram-Schmidt (Zhou et al. 2019); identity at (1,0,0, 0,1,0)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2)
    return torch.stack([b1, b2, b3], -1)
