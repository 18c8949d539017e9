"""The ``params`` dict: validation and resolution into the world transforms,
albedos, lights and camera pose that the kernels differentiate.

Every key is optional and differentiable:

=====================  =========================  ===========================================
key                    shape                      meaning
=====================  =========================  ===========================================
translation            (3,) one mesh, or (M, 3)   added to each mesh's rest pose
rotation               (3,) or (M, 3)             axis-angle (radians) about each mesh's pivot
camera_translation     (3,)                       added to the camera centre (world frame)
camera_rotation        (3,)                       axis-angle applied to the camera-to-world rotation
albedo                 (3,) or (M, 3)             replaces each mesh's albedo
light_intensity        (L,) or (L, 3)             replaces each light's intensity
light_position         (3,) one light, or (L, 3)  replaces each light's position
=====================  =========================  ===========================================

Batches: a leading dimension B on any of them, ``(B, 3)`` / ``(B, M, 3)`` /
``(B, L)`` ..., renders B images ``(B, H, W, 3)`` in one call; every batched
key must have the same B. A shape that reads as unbatched is unbatched: with
one mesh, ``(1, 3)`` is the mesh's translation, not a batch of one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import _checks

MESH_KEYS = ("translation", "rotation", "albedo")
CAMERA_KEYS = ("camera_translation", "camera_rotation")
LIGHT_KEYS = ("light_intensity", "light_position")
KEYS = MESH_KEYS + CAMERA_KEYS + LIGHT_KEYS

F64 = torch.float64


@dataclass
class Resolved:
    """Inputs of the render Function: float64 CPU tensors, differentiable
    with respect to the user's params through ordinary torch ops."""

    R: torch.Tensor          # (M, 3, 3) mesh rotations
    t: torch.Tensor          # (M, 3) mesh translations
    albedo: torch.Tensor     # (M, 3)
    light_pos: torch.Tensor  # (L, 3)
    light_I: torch.Tensor    # (L, 3)
    cam_R: torch.Tensor      # (3, 3) camera-to-world rotation
    cam_t: torch.Tensor      # (3,) camera centre
    dtype: torch.dtype       # of the returned image
    device: torch.device

    def tensors(self) -> tuple:
        return (self.R, self.t, self.albedo, self.light_pos, self.light_I, self.cam_R, self.cam_t)


def axis_angle_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula for (..., 3) axis-angle vectors, smooth at zero
    (a Taylor series below 1e-4 rad keeps the gradient finite there)."""
    theta2 = (w * w).sum(-1)
    small = theta2 < 1e-8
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


def _per_item(value: torch.Tensor, key: str, count: int, what: str, allow_scalar_rows: bool = False) -> torch.Tensor:
    """(count, 3) from (3,) when count == 1, or from (count, 3); with
    allow_scalar_rows also (count,) -> grey rows."""
    if value.shape == (count, 3):
        return value
    if value.shape == (3,) and count == 1:
        return value.reshape(1, 3)
    if allow_scalar_rows and value.shape == (count,):
        return value.reshape(count, 1).expand(count, 3)
    if allow_scalar_rows and count == 1 and value.shape == ():
        return value.reshape(1, 1).expand(1, 3)
    shapes = f"({count}, 3)" + (" or (3,)" if count == 1 else "") + (f" or ({count},)" if allow_scalar_rows else "")
    raise ValueError(f"params[{key!r}]: expected shape {shapes} for {count} {what}, got {tuple(value.shape)}")


def _unbatched_shapes(key: str, M: int, L: int) -> list:
    if key in MESH_KEYS:
        return [(M, 3)] + ([(3,)] if M == 1 else [])
    if key in CAMERA_KEYS:
        return [(3,)]
    if key == "light_position":
        return [(L, 3)] + ([(3,)] if L == 1 else [])
    return [(L, 3), (L,)] + ([(), (3,)] if L == 1 else [])  # light_intensity


def _checked(params) -> dict:
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise TypeError(f"params: expected a dict of tensors, got {type(params).__name__}")
    unknown = sorted(set(params) - set(KEYS))
    if unknown:
        raise ValueError(f"params: unknown key(s) {unknown}; known keys are {list(KEYS)}")
    return {k: _checks.finite_tensor(v, f"params[{k!r}]") for k, v in params.items()}


def split_batch(params, num_meshes: int, num_lights: int):
    """(B, [params of each batch element]) for batched params, (None, [params]) otherwise."""
    values = _checked(params)
    sizes = {}
    for k, v in values.items():
        shapes = _unbatched_shapes(k, num_meshes, num_lights)
        if tuple(v.shape) not in shapes and v.dim() >= 1 and tuple(v.shape[1:]) in shapes:
            sizes[k] = v.shape[0]
    if not sizes:
        return None, [values]
    B = next(iter(sizes.values()))
    for k, b in sizes.items():
        if b != B:
            raise ValueError(f"params[{k!r}]: batch size {b} differs from the batch size {B} of "
                             f"params[{next(iter(sizes))!r}]")
    if B == 0:
        raise ValueError(f"params[{next(iter(sizes))!r}]: empty batch")
    return B, [{k: (v[b] if k in sizes else v) for k, v in values.items()} for b in range(B)]


def resolve(params, meshes, lights, camera) -> Resolved:
    values = _checked(params)
    dtype = next((v.dtype for v in values.values()), torch.get_default_dtype())
    device = next((v.device for v in values.values()), torch.device("cpu"))
    for k, v in values.items():
        if v.device != device:
            raise ValueError(f"params[{k!r}]: on {v.device}, but other params are on {device}")
    cpu = {k: v.to(device="cpu", dtype=F64) for k, v in values.items()}
    for k, v in cpu.items():
        limit = _checks.MAX_RADIOMETRIC if k in ("albedo", "light_intensity") else (
            1e6 if k.endswith("rotation") else _checks.MAX_COORD)
        _checks.bounded(v, f"params[{k!r}]", limit)

    M, L = len(meshes), len(lights)
    if "translation" in cpu:
        t = _per_item(cpu["translation"], "translation", M, "mesh(es)")
    else:
        t = torch.zeros(M, 3, dtype=F64)
    if "rotation" in cpu:
        R = axis_angle_to_matrix(_per_item(cpu["rotation"], "rotation", M, "mesh(es)"))
    else:
        R = torch.eye(3, dtype=F64).repeat(M, 1, 1)
    if "albedo" in cpu:
        albedo = _per_item(cpu["albedo"], "albedo", M, "mesh(es)")
        if bool((albedo.detach() < 0).any()):
            raise ValueError("params['albedo']: must be non-negative")
    else:
        albedo = torch.as_tensor(np.stack([m.albedo for m in meshes]), dtype=F64)

    if "light_position" in cpu:
        light_pos = _per_item(cpu["light_position"], "light_position", L, "light(s)")
    else:
        light_pos = torch.as_tensor(np.array([l.position for l in lights]).reshape(L, 3), dtype=F64)
    if "light_intensity" in cpu:
        light_I = _per_item(cpu["light_intensity"], "light_intensity", L, "light(s)", allow_scalar_rows=True)
        if bool((light_I.detach() < 0).any()):
            raise ValueError("params['light_intensity']: must be non-negative")
    else:
        light_I = torch.as_tensor(np.array([l.intensity for l in lights]).reshape(L, 3), dtype=F64)

    cam_R = torch.as_tensor(camera.rotation, dtype=F64)
    cam_t = torch.as_tensor(camera.position, dtype=F64)
    for key in CAMERA_KEYS:
        if key in cpu and cpu[key].shape != (3,):
            raise ValueError(f"params[{key!r}]: expected shape (3,), got {tuple(cpu[key].shape)}")
    if "camera_rotation" in cpu:
        cam_R = axis_angle_to_matrix(cpu["camera_rotation"]) @ cam_R
    if "camera_translation" in cpu:
        cam_t = cam_t + cpu["camera_translation"]
    return Resolved(R, t.contiguous(), albedo.contiguous(), light_pos.contiguous(), light_I.contiguous(),
                    cam_R, cam_t, dtype, device)
