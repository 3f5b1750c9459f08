"""Rotation helpers in torch (quaternions are w, x, y, z), differentiable."""

from __future__ import annotations

import torch

from ..kernels.reference import quat_to_matrix  # one definition, shared with the reference renderer

__all__ = ["quat_to_matrix", "matrix_to_quat", "quat_multiply", "rotation_6d_to_matrix"]


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions w, x, y, z with w >= 0.

    Each of the four standard branches is computed and the best-conditioned one
    (largest denominator) is picked, so the result is stable for every rotation.
    """
    m = R
    t = torch.stack([1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                     1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    s = 2 * torch.sqrt(t.clamp_min(1e-12))  # 4 |component| of each branch's pivot
    cands = torch.stack([
        torch.stack([s[..., 0] / 4, (m[..., 2, 1] - m[..., 1, 2]) / s[..., 0], (m[..., 0, 2] - m[..., 2, 0]) / s[..., 0],
                     (m[..., 1, 0] - m[..., 0, 1]) / s[..., 0]], -1),
        torch.stack([(m[..., 2, 1] - m[..., 1, 2]) / s[..., 1], s[..., 1] / 4, (m[..., 0, 1] + m[..., 1, 0]) / s[..., 1],
                     (m[..., 0, 2] + m[..., 2, 0]) / s[..., 1]], -1),
        torch.stack([(m[..., 0, 2] - m[..., 2, 0]) / s[..., 2], (m[..., 0, 1] + m[..., 1, 0]) / s[..., 2], s[..., 2] / 4,
                     (m[..., 1, 2] + m[..., 2, 1]) / s[..., 2]], -1),
        torch.stack([(m[..., 1, 0] - m[..., 0, 1]) / s[..., 3], (m[..., 0, 2] + m[..., 2, 0]) / s[..., 3],
                     (m[..., 1, 2] + m[..., 2, 1]) / s[..., 3], s[..., 3] / 4], -1),
    ], -2)  # (..., 4 branches, 4)
    best = t.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q * torch.where(q[..., :1] < 0, -1.0, 1.0)
    return q / q.norm(dim=-1, keepdim=True)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of w, x, y, z quaternions (rotation b, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) two columns -> rotation by Gram-Schmidt (Zhou et al. 2019); identity at (1,0,0, 0,1,0)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2)
    return torch.stack([b1, b2, b3], -1)
