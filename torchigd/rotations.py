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

def _rodrigues_kernel(w, shape):
    """R (*shape[:-1], 3, 3) and dR/dw (..., 3, 3, 3) of a CPU tensor w reshaped to `shape` (..., 3), by
    the C++ kernel (csrc/rotation.h: the coefficients and series of axis_angle_to_matrix) in float64."""
    from ._op import _tracer  # (lru-cached: an import statement per call costs more, after a render)

    R, J = _tracer().rodrigues(w.detach().numpy())  # float32 is widened exactly by the binding (forcecast)
    lead = tuple(shape[:-1])
    return torch.from_numpy(R.reshape(lead + (3, 3))), torch.from_numpy(J.reshape(lead + (3, 3, 3)))


def _rodrigues_vjp(J, grad_R):
    """The gradient of w (its computed shape (..., 3)) from that of R = rotation_matrices(w), given the
    kernel's dR/dw J (..., 3, 3, 3)."""
    return (J * grad_R[..., None]).sum((-3, -2))


class _Rodrigues(torch.autograd.Function):
    """axis_angle_to_matrix on a CPU float tensor, reshaped to `shape` and computed in float64, as one
    autograd node (the cast and the reshape included): the Jacobian comes with R, and the backward
    is one contraction (create_graph differentiates the torch formula instead, so that second
    derivatives stay exact)."""

    @staticmethod
    def forward(ctx, w, shape=None):
        shape = tuple(w.shape) if shape is None else tuple(shape)
        R, J = _rodrigues_kernel(w, shape)
        ctx.shape = shape
        ctx.save_for_backward(w, J)
        ctx.save_for_forward(J)
        return R

    @staticmethod
    def backward(ctx, grad_R):
        w, J = ctx.saved_tensors
        if torch.is_grad_enabled():
            with torch.enable_grad():
                (g,) = torch.autograd.grad(axis_angle_to_matrix(w.to(torch.float64).reshape(ctx.shape)), w, grad_R,
                                           create_graph=True)
            return g, None
        return _rodrigues_vjp(J, grad_R).reshape(w.shape).to(w.dtype), None

    @staticmethod
    def jvp(ctx, dw, _shape=None):
        J = ctx.saved_tensors[-1]  # what save_for_forward kept
        return (J * dw.to(torch.float64).reshape(ctx.shape)[..., None, None, :]).sum(-1)


def rotation_matrices(w: torch.Tensor, shape=None) -> torch.Tensor:
    """axis_angle_to_matrix for the render's params: float64 matrices of w reshaped to `shape`
    (default: its own), the same values, in one autograd node when w is a plain CPU float tensor
    in eager mode (cast and reshape included; the torch formula under torch.compile and torch.func)."""
    from .params import _forward_ad_active, _is_transformed, _transform_active

    shape = tuple(w.shape) if shape is None else tuple(shape)
    if torch.compiler.is_compiling() or _is_transformed(w) or _transform_active() or w.device.type != "cpu" or \
            w.dtype not in (torch.float64, torch.float32):
        return axis_angle_to_matrix(w.to(device="cpu", dtype=torch.float64).reshape(shape))
    if not w.requires_grad and not _forward_ad_active():
        return _rodrigues_kernel(w, shape)[0]
    return _Rodrigues.apply(w, shape)
