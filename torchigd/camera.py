"""Pinhole cameras in the OpenCV frame (camera x right, y down, z forward).

Pixel convention: image coordinates (u, v) are continuous, in pixels, u to
the right and v down, with the *corner* of the image at (0, 0): pixel
(row r, column c) covers [c, c+1) x [r, r+1) and its centre is (c + 1/2,
r + 1/2) (METHOD.md section 1). OpenCV puts pixel centres at integers, so a
point OpenCV projects to (u_cv, v_cv) lies at (u_cv + 1/2, v_cv + 1/2) here;
``Camera.from_opencv`` and ``Camera.to_opencv`` convert.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from . import _checks


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)  # a private copy: the caller's array can change, this one cannot
    a.setflags(write=False)
    return a


class Camera:
    """A pinhole camera: intrinsics (pixels) and a camera-to-world pose.

    Build one with :meth:`look_at` or :meth:`from_opencv`. ``rotation`` is
    the camera-to-world rotation whose columns are the camera's x (right),
    y (down) and z (forward) axes in world coordinates; ``position`` is its
    centre. A world point x is seen at x_cam = rotation^T (x - position),
    and projects to u = fx x_cam/z_cam + cx, v = fy y_cam/z_cam + cy in the
    pixel convention of this module (pixel corners at integers).

    A Camera is immutable (its arrays are read-only): move it for a render
    through ``params["camera_translation"]`` / ``["camera_rotation"]``
    (differentiable), or build a new one.
    """

    def __init__(self, width, height, fx, fy, cx, cy, rotation, position):
        self.width = _checks.positive_int(width, "width", _checks.MAX_IMAGE_SIDE)
        self.height = _checks.positive_int(height, "height", _checks.MAX_IMAGE_SIDE)
        for name, val in (("fx", fx), ("fy", fy)):
            val = _checks.real_number(val, name)
            if not (math.isfinite(val) and 0 < val < 1e12):
                raise ValueError(f"{name}: focal length must be a positive finite number (pixels), got {val}")
        for name, val in (("cx", cx), ("cy", cy)):
            if not math.isfinite(_checks.real_number(val, name)) or abs(val) > 1e12:
                raise ValueError(f"{name}: principal point must be finite, got {val}")
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        R = _checks.float_array(rotation, "rotation", (3, 3))
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("rotation: expected a proper rotation matrix (orthonormal, det +1)")
        self._rotation = _readonly(R)
        self._position = _readonly(_checks.bounded(_checks.vec3(position, "position"), "position", _checks.MAX_COORD))
        # the render path reads torch, not numpy (so that torch.compile can trace it)
        self._t = (torch.tensor(self._rotation), torch.tensor(self._position),
                   torch.tensor([self.fx, self.fy, self.cx, self.cy], dtype=torch.float64))

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) camera-to-world rotation (read-only)."""
        return self._rotation

    @property
    def position(self) -> np.ndarray:
        """(3,) camera centre in the world (read-only)."""
        return self._position

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0), fov=45.0, width=256, height=256) -> "Camera":
        """A camera at ``eye`` looking at ``target``; ``fov`` is horizontal, in degrees; the image centre is the optical axis."""
        eye = _checks.vec3(eye, "eye")
        target = _checks.vec3(target, "target")
        up = _checks.vec3(up, "up")
        width = _checks.positive_int(width, "width", _checks.MAX_IMAGE_SIDE)
        height = _checks.positive_int(height, "height", _checks.MAX_IMAGE_SIDE)
        if isinstance(fov, bool) or not isinstance(fov, (int, float, np.floating, np.integer)):
            raise TypeError(f"fov: expected a number of degrees, got {fov!r}")
        if not (math.isfinite(fov) and 0 < fov < 180):
            raise ValueError(f"fov: expected degrees in (0, 180), got {fov}")
        _checks.bounded(eye, "eye", _checks.MAX_COORD)
        _checks.bounded(target, "target", _checks.MAX_COORD)
        forward = target - eye
        dist = np.linalg.norm(forward)
        if dist <= 1e-12 * max(1.0, np.abs(eye).max()):
            raise ValueError("eye, target: must differ (the view direction is undefined)")
        forward = forward / dist
        if np.linalg.norm(up) == 0:
            raise ValueError("up: must be a non-zero vector")
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9 * np.linalg.norm(up):
            raise ValueError("up: must not be parallel to the view direction (target - eye)")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        fx = 0.5 * width / math.tan(math.radians(fov) / 2)
        if not (math.isfinite(fx) and fx < 1e12):
            raise ValueError(f"fov: {fov} degrees is too narrow to represent")
        R = np.stack([right, down, forward], axis=1)
        return cls(width, height, fx, fx, width / 2.0, height / 2.0, R, eye)

    @classmethod
    def from_opencv(cls, K, R, t, width, height) -> "Camera":
        """From OpenCV intrinsics ``K`` (3x3, pixel centres at integers) and
        extrinsics ``x_cam = R x_world + t``: the camera whose renders put a
        point where ``cv2.projectPoints`` does (plus the half pixel of the
        convention change: c = c_cv + 1/2)."""
        K = _checks.float_array(K, "K", (3, 3))
        R = _checks.float_array(R, "R", (3, 3))
        t = _checks.float_array(t, "t").reshape(-1)
        _checks.check_shape(t.shape, (3,), "t")
        if abs(K[0, 1]) > 1e-12 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-12) or abs(K[1, 0]) > 1e-12:
            raise ValueError("K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("R: expected a proper rotation matrix (orthonormal, det +1)")
        return cls(width, height, K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, R.T, -R.T @ t)

    def to_opencv(self) -> tuple:
        """(K, R, t) in OpenCV's conventions: ``from_opencv(*cam.to_opencv(), w, h)`` is this camera."""
        K = np.array([[self.fx, 0, self.cx - 0.5], [0, self.fy, self.cy - 0.5], [0, 0, 1.0]])
        R = self.rotation.T.copy()
        return K, R, -R @ self.position

    @property
    def K(self) -> np.ndarray:
        """Intrinsics in this library's convention (pixel corners at integers); see ``to_opencv`` for OpenCV's."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def project(self, points):
        """World points (..., 3) to image positions (..., 2) in pixels (u right, v
        down, pixel corners at integers), and a mask (...) of the points in front
        of the camera (z_cam > 0; the others get NaN positions, not a plausible pixel).

        Accepts numpy or torch; torch inputs keep their autograd graph (the
        projection is differentiable), numpy inputs give numpy outputs."""
        as_numpy = not isinstance(points, torch.Tensor)
        p = torch.as_tensor(_checks.float_array(points, "points")) if as_numpy else points
        if p.shape[-1:] != (3,):
            raise ValueError(f"points: expected shape (..., 3), got {tuple(p.shape)}")
        if not p.is_floating_point():
            p = p.to(torch.get_default_dtype())
        R = torch.tensor(self.rotation, dtype=p.dtype, device=p.device)
        c = torch.tensor(self.position, dtype=p.dtype, device=p.device)
        pc = (p - c) @ R
        z = pc[..., 2]
        front = z > 0
        safe = torch.where(front, z, torch.ones_like(z))
        uv = torch.stack([self.fx * pc[..., 0] / safe + self.cx, self.fy * pc[..., 1] / safe + self.cy], -1)
        uv = torch.where(front[..., None], uv, torch.full_like(uv, float("nan")))
        return (uv.numpy(), front.numpy()) if as_numpy else (uv, front)

    def rays(self, dtype=torch.float64):
        """Camera rays through the pixel centres: origins and unit directions, (H, W, 3) torch tensors (world frame)."""
        v, u = torch.meshgrid(torch.arange(self.height, dtype=dtype) + 0.5, torch.arange(self.width, dtype=dtype) + 0.5,
                              indexing="ij")
        d_cam = torch.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, torch.ones_like(u)], -1)
        d = d_cam @ torch.tensor(self.rotation, dtype=dtype).T
        d = d / d.norm(dim=-1, keepdim=True)
        return torch.tensor(self.position, dtype=dtype).expand_as(d).clone(), d

    def __eq__(self, other):
        return isinstance(other, Camera) and (self.width, self.height, self.fx, self.fy, self.cx, self.cy) == (
            other.width, other.height, other.fx, other.fy, other.cx, other.cy) and np.array_equal(
            self.rotation, other.rotation) and np.array_equal(self.position, other.position)

    __hash__ = object.__hash__

    def __repr__(self):
        forward = self.rotation[:, 2]
        return (f"Camera({self.width}x{self.height}, fx={self.fx:.4g}, fy={self.fy:.4g}, cx={self.cx:.4g}, "
                f"cy={self.cy:.4g}, position={np.round(self.position, 6).tolist()}, "
                f"forward={np.round(forward, 6).tolist()}, down={np.round(self.rotation[:, 1], 6).tolist()})")
