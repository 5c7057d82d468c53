"""SE(3)/SO(3) helpers in torch (the SDK has the float64 numpy twins)."""

from __future__ import annotations

import torch


def svd_orthogonalize(m9: torch.Tensor) -> torch.Tensor:
    """Nearest rotation to a raw 9-D output (row-major 3x3), as Pi3 does.

    ``[..., 9] -> [..., 3, 3]``. Computed in float64 for stability.
    """
    M = m9.reshape(*m9.shape[:-1], 3, 3).double()  # [..., 3, 3]
    U, _, Vh = torch.linalg.svd(M)
    det = torch.det(U @ Vh)
    D = torch.ones_like(U[..., 0])  # [..., 3]
    D = torch.cat([D[..., :2], det[..., None]], dim=-1)
    R = (U * D[..., None, :]) @ Vh
    return R.to(m9.dtype)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle ``[..., 3]`` -> rotation ``[..., 3, 3]`` (Rodrigues, safe at 0)."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    theta = theta2.clamp_min(1e-24).sqrt()
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    x, y, z = w.unbind(-1)
    O = torch.zeros_like(x)
    Wx = torch.stack([O, -z, y, z, O, -x, -y, x, O], dim=-1).reshape(*w.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(Wx)
    return eye + a * Wx + b * (Wx @ Wx)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation ``[..., 3, 3]`` -> axis-angle ``[..., 3]``."""
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = ((tr - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7)
    theta = torch.acos(cos)
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = torch.sin(theta)
    scale = torch.where(s.abs() < 1e-6, 0.5 + theta**2 / 12, theta / (2 * s.clamp_min(1e-12)))
    return v * scale[..., None]


def geodesic_angle(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Angle (rad) of ``R_a^T R_b``; ``[..., 3, 3] -> [...]``."""
    Rr = R_a.transpose(-1, -2) @ R_b
    tr = Rr[..., 0, 0] + Rr[..., 1, 1] + Rr[..., 2, 2]
    v = torch.stack([Rr[..., 2, 1] - Rr[..., 1, 2], Rr[..., 0, 2] - Rr[..., 2, 0], Rr[..., 1, 0] - Rr[..., 0, 1]], -1)
    # atan2 form: exact near 0 and pi, finite gradient everywhere (eps under the sqrt)
    sin = 0.5 * ((v * v).sum(-1) + 1e-14).sqrt()
    return torch.atan2(sin, (tr - 1) / 2)


def make_T(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``[..., 3, 3]``, ``[..., 3]`` -> homogeneous ``[..., 4, 4]``."""
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def compose_chain(T_rel: torch.Tensor) -> torch.Tensor:
    """Adjacent ``T_{i-1<-i}`` ``[B, S-1, 4, 4]`` -> ``T_{0<-i}`` ``[B, S, 4, 4]``."""
    B, n = T_rel.shape[:2]
    out = [torch.eye(4, dtype=T_rel.dtype, device=T_rel.device).expand(B, 4, 4)]
    for i in range(n):
        out.append(out[-1] @ T_rel[:, i])
    return torch.stack(out, dim=1)
