"""Training losses.  `apply_residual` is the differentiable twin of
`service.geometry.cascade.pose_update`; a test holds the two equal."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def axis_angle_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """(B,3) -> (B,3,3), Rodrigues with a series expansion near zero."""
    theta = v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = v / theta
    zero = torch.zeros_like(v[..., 0])
    kx, ky, kz = k.unbind(-1)
    kmat = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(*v.shape, 3)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(kmat)
    small = (theta < 1e-6)[..., None]
    vx, vy, vz = v.unbind(-1)
    vmat = torch.stack([zero, -vz, vy, vz, zero, -vx, -vy, vx, zero], -1).reshape(*v.shape, 3)
    return torch.where(small, eye + vmat, eye + s * kmat + (1 - c) * (kmat @ kmat))


def apply_residual(pose: torch.Tensor, residual: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """pose (B,3,4) in its stage camera, residual (B,6), K (B,3,3) -> updated pose (B,3,4)."""
    R = axis_angle_to_matrix(residual[:, :3]) @ pose[:, :, :3]
    half = K[:, 0, 2:3]
    uv = K[:, :2, 2] + residual[:, 3:5] * half
    ones = torch.ones_like(uv[:, :1])
    ray = torch.linalg.solve(K, torch.cat([uv, ones], 1)[..., None])[..., 0]
    depth = pose[:, :, 3].norm(dim=1, keepdim=True) / torch.pow(2.0, residual[:, 5:6])
    return torch.cat([R, (F.normalize(ray, dim=1) * depth)[..., None]], 2)


def point_loss(pred: torch.Tensor, target: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Mean distance between `points` (P,3) moved by the predicted and by the true pose."""
    a = points @ pred[:, :, :3].transpose(1, 2) + pred[:, None, :, 3]
    b = points @ target[:, :, :3].transpose(1, 2) + target[:, None, :, 3]
    return (a - b).norm(dim=-1).mean()


def bin_targets(residual: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Index of the bin nearest to each true component: (B,6), centres (6,bins) -> (B,6)."""
    return (residual[..., None] - centres[None]).abs().argmin(-1)
