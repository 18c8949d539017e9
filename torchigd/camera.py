"""Pinhole cameras. Internally the OpenCV convention: camera x right, y down,
z forward; image u to the right, v down, pixel (r, c) covers [c, c+1) x [r, r+1)."""
from __future__ import annotations

import math

import numpy as np

from . import _checks


class Camera:
    """A pinhole camera: intrinsics (pixels) and a camera-to-world pose.

    Build one with :meth:`look_at` or :meth:`from_opencv`. ``rotation`` is
    the camera-to-world rotation whose columns are the camera's x (right),
    y (down) and z (forward) axes in world coordinates; ``position`` is its
    centre.
    """

    def __init__(self, width, height, fx, fy, cx, cy, rotation, position):
        self.width = _checks.positive_int(width, "width", _checks.MAX_IMAGE_SIDE)
        self.height = _checks.positive_int(height, "height", _checks.MAX_IMAGE_SIDE)
        for name, val in (("fx", fx), ("fy", fy)):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"{name}: focal length must be a positive finite number, got {val}")
        for name, val in (("cx", cx), ("cy", cy)):
            if not math.isfinite(val):
                raise ValueError(f"{name}: principal point must be finite, got {val}")
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        R = _checks.float_array(rotation, "rotation", (3, 3))
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("rotation: expected a proper rotation matrix (orthonormal, det +1)")
        self.rotation = R
        self.position = _checks.bounded(_checks.vec3(position, "position"), "position", _checks.MAX_COORD)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0), fov=45.0, width=256, height=256) -> "Camera":
        """A camera at ``eye`` looking at ``target``; ``fov`` is horizontal, in degrees."""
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
        """From OpenCV intrinsics ``K`` (3x3) and extrinsics ``x_cam = R x_world + t``."""
        K = _checks.float_array(K, "K", (3, 3))
        R = _checks.float_array(R, "R", (3, 3))
        t = _checks.float_array(t, "t").reshape(-1)
        _checks.check_shape(t.shape, (3,), "t")
        if abs(K[0, 1]) > 1e-12 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-12) or abs(K[1, 0]) > 1e-12:
            raise ValueError("K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("R: expected a proper rotation matrix (orthonormal, det +1)")
        return cls(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], R.T, -R.T @ t)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def project(self, points) -> np.ndarray:
        """World points (N, 3) to image positions (N, 2) in pixels (u right, v down)."""
        p = _checks.float_array(points, "points", (None, 3))
        pc = (p - self.position) @ self.rotation
        return np.stack([self.fx * pc[:, 0] / pc[:, 2] + self.cx, self.fy * pc[:, 1] / pc[:, 2] + self.cy], axis=1)

    def __repr__(self):
        return f"Camera({self.width}x{self.height}, fx={self.fx:.4g}, position={self.position.tolist()})"
