"""Training loss of the Pose Refiner (paper section 2), in torch.

On a predicted and a target normalised sequence (B, 9, L):
``1.0 * geodesic SO(3) + 5.0 * L1 (6D rotation and translation) + 3.0 * velocity + 0.1 * rFFT magnitude``,
applied to both the final and the stage-1 outputs. Translations are compared in normalised units
(units of s_p = 0.1 m), so the L1, velocity and spectrum terms weigh rotation entries and positions alike.
"""

from __future__ import annotations

import torch

WEIGHTS: dict[str, float] = {"geodesic": 1.0, "l1": 5.0, "velocity": 3.0, "fft": 0.1}


def rot6d_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """(B, 6, L) -> (B, L, 3, 3) by Gram-Schmidt (columns b1, b2, b1 x b2)."""
    a1, a2 = r[:, 0:3].transpose(1, 2), r[:, 3:6].transpose(1, 2)
    b1 = a1 / torch.linalg.vector_norm(a1, dim=-1, keepdim=True).clamp_min(1e-8)
    a2p = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2p / torch.linalg.vector_norm(a2p, dim=-1, keepdim=True).clamp_min(1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def geodesic(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean geodesic angle (rad) between the rotations of two (B, 9, L) sequences.

    Uses ``atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2)`` on M = R_pred^T R_target, smooth at zero angle (the
    sine term is shifted so that it is exactly zero for identical rotations).
    """
    M = rot6d_to_matrix(pred[:, :6]).transpose(-1, -2) @ rot6d_to_matrix(target[:, :6])
    v = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    eps = 1e-12
    s = 0.5 * (torch.sqrt((v * v).sum(-1) + eps) - eps**0.5)
    c = 0.5 * (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0)
    return torch.atan2(s, c).mean()


def l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference of the 9-D representation."""
    return (pred - target).abs().mean()


def velocity(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference of the frame-to-frame differences (temporal derivative per frame)."""
    return (torch.diff(pred, dim=-1) - torch.diff(target, dim=-1)).abs().mean()


def fft_magnitude(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference of the real-FFT magnitudes along time (orthonormal scaling)."""
    fp = torch.fft.rfft(pred, dim=-1, norm="ortho")
    ft = torch.fft.rfft(target, dim=-1, norm="ortho")
    mp = torch.sqrt(fp.real**2 + fp.imag**2 + 1e-12)
    mt = torch.sqrt(ft.real**2 + ft.imag**2 + 1e-12)
    return (mp - mt).abs().mean()


def terms(pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """The four unweighted loss terms of one output."""
    return {
        "geodesic": geodesic(pred, target),
        "l1": l1(pred, target),
        "velocity": velocity(pred, target),
        "fft": fft_magnitude(pred, target),
    }


def refiner_loss(
    x1: torch.Tensor, xs: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss on the stage-1 output ``x1`` and the final output ``xs`` against ``target`` (B, 9, L).

    Returns the scalar loss and its weighted parts (floats, for logging).
    """
    total = torch.zeros((), dtype=target.dtype)
    parts: dict[str, float] = {}
    for tag, out in (("s1", x1), ("s2", xs)):
        for name, value in terms(out, target).items():
            w = WEIGHTS[name] * value
            total = total + w
            parts[f"{tag}_{name}"] = float(w.detach())
    return total, parts
