"""Rotations as torch code: axis-angle <-> matrix, batched over leading
dimensions, differentiable, stable near 0 and near pi. ``params["rotation"]``
and ``params["camera_rotation"]`` are axis-angle vectors (radians); these
bring rotation matrices from OpenCV, scipy or PyTorch3D to that form.
The render itself turns them into matrices with ``rotation_matrices``: the
same formula, in one autograd node (the C++ kernel computes R and dR/dw)."""
from __future__ import annotations

import torch

# Below this angle (squared) Taylor series replace sin(t)/t and (1 - cos t)/t^2.
_SMALL2 = 1e-8


def axis_angle_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula for (..., 3) axis-angle vectors: (..., 3, 3) rotation
    matrices. Smooth at zero (a Taylor series below 1e-4 rad keeps the gradient finite)."""
    w = torch.as_tensor(w)
    if not w.is_floating_point():
        w = w.to(torch.get_default_dtype())
    if w.shape[-1:] != (3,):
        raise ValueError(f"w: expected shape (..., 3) of axis-angle vectors, got {tuple(w.shape)}")
    theta2 = (w * w).sum(-1)
    small = theta2 < _SMALL2
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1 - theta2 / 6 + theta2 * theta2 / 120, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24 + theta2 * theta2 / 720, (1 - torch.cos(theta)) / safe2)
    zero = torch.zeros_like(w[..., 0])
    K = torch.stack(
        [zero, -w[..., 2], w[..., 1], w[..., 2], zero, -w[..., 0], -w[..., 1], w[..., 0], zero], dim=-1
    ).reshape(w.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices to (..., 3) axis-angle vectors (angle in [0, pi]).

    Stable everywhere: near 0 the axis comes from the antisymmetric part with
    a series for angle/sin(angle); near pi (where the antisymmetric part
    vanishes) from the symmetric part R + R^T - (1 + cos) I = 2 (1 - cos) a a^T,
    its sign fixed by the antisymmetric part. Pass proper rotations
    (orthonormal, det +1)."""
    R = torch.as_tensor(R)
    if not R.is_floating_point():
        R = R.to(torch.get_default_dtype())
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R: expected shape (..., 3, 3), got {tuple(R.shape)}")
    skew = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2).clamp(-1, 1)
    sin = 0.5 * skew.norm(dim=-1)
    angle = torch.atan2(sin, cos)
    # away from pi: w = angle / (2 sin) * skew, with angle/sin -> 1 + angle^2/6 near 0
    small = sin < 1e-6
    ratio = torch.where(small, 1 + angle * angle / 6, angle / torch.where(small, torch.ones_like(sin), sin))
    w_regular = 0.5 * ratio[..., None] * skew
    # near pi: the axis from the symmetric part's largest column
    sym = (R + R.transpose(-1, -2)) / 2 - cos[..., None, None] * torch.eye(3, dtype=R.dtype, device=R.device)
    diag = torch.diagonal(sym, dim1=-2, dim2=-1)
    k = diag.argmax(-1, keepdim=True)
    col = torch.gather(sym, -1, k[..., None, :].expand(*sym.shape[:-1], 1))[..., 0]
    axis = col / col.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    sign = torch.where((axis * skew).sum(-1) < 0, -torch.ones_like(sin), torch.ones_like(sin))
    w_pi = (sign * angle)[..., None] * axis
    near_pi = cos < -0.99
    return torch.where(near_pi[..., None], w_pi, w_regular)


# ---- the render's own rotations: one autograd node instead of some thirty -----------------------------

def _rodrigues_kernel(w):
    """R (..., 3, 3) and dR/dw (..., 3, 3, 3) of a CPU float64 tensor w (..., 3), by the C++
    kernel (csrc/rotation.h: the coefficients and series of axis_angle_to_matrix)."""
    from . import _tracer

    R, J = _tracer.rodrigues(w.detach().numpy())
    shape = w.shape[:-1]
    return torch.from_numpy(R).reshape(shape + (3, 3)), torch.from_numpy(J).reshape(shape + (3, 3, 3))


class _Rodrigues(torch.autograd.Function):
    """axis_angle_to_matrix on a CPU float64 tensor as one autograd node: the Jacobian comes
    with R, and the backward is one contraction (create_graph differentiates the torch
    formula instead, so that second derivatives stay exact)."""

    @staticmethod
    def forward(ctx, w):
        R, J = _rodrigues_kernel(w)
        ctx.save_for_backward(w, J)
        ctx.save_for_forward(J)
        return R

    @staticmethod
    def backward(ctx, grad_R):
        w, J = ctx.saved_tensors
        if torch.is_grad_enabled():
            with torch.enable_grad():
                (g,) = torch.autograd.grad(axis_angle_to_matrix(w), w, grad_R, create_graph=True)
            return g
        return (J * grad_R[..., None]).sum((-3, -2))

    @staticmethod
    def jvp(ctx, dw):
        J = ctx.saved_tensors[-1]  # what save_for_forward kept
        return (J * dw[..., None, None, :]).sum(-1)


def rotation_matrices(w: torch.Tensor) -> torch.Tensor:
    """axis_angle_to_matrix for the render's params: the same values, in one autograd node when w
    is a plain CPU float64 tensor in eager mode (the torch formula under torch.compile and torch.func)."""
    from .params import _forward_ad_active, _is_transformed

    if torch.compiler.is_compiling() or _is_transformed(w) or w.device.type != "cpu" or w.dtype != torch.float64:
        return axis_angle_to_matrix(w)
    if not w.requires_grad and not _forward_ad_active():
        return _rodrigues_kernel(w)[0]
    return _Rodrigues.apply(w)
