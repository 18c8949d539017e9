"""Scene description: triangle meshes and point lights."""
from __future__ import annotations

import os
import threading
import weakref

import numpy as np

from . import _checks


class Mesh:
    """A rigid triangle mesh with a Lambertian RGB albedo.

    Args:
        vertices: (V, 3) float rest positions (numpy or torch).
        faces: (F, 3) integer vertex indices.
        albedo: scalar or RGB reflectance in [0, 1] (values above 1 are allowed but not energy conserving).
        pivot: (3,) centre of rotation in the rest frame; default: centroid of the vertices.

    Its pose is set per render through ``params`` ("translation", "rotation"):
    ``x_world = R (x - pivot) + pivot + t``. The Embree BVH is built on first
    use and reused while the Mesh lives.
    """

    def __init__(self, vertices, faces, albedo=(0.8, 0.8, 0.8), pivot=None):
        v = _checks.float_array(vertices, "vertices")
        _checks.check_shape(v.shape, (None, 3), "vertices")
        _checks.bounded(v, "vertices", _checks.MAX_COORD)
        if v.shape[0] == 0:
            raise ValueError("vertices: the mesh is empty (no vertices)")
        f = _checks.to_numpy(faces, "faces")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces: expected shape (F, 3) of triangles, got {tuple(f.shape)}")
        if f.shape[0] == 0:
            raise ValueError("faces: the mesh is empty (no faces)")
        if not np.issubdtype(f.dtype, np.integer):
            if np.issubdtype(f.dtype, np.floating) and np.all(np.isfinite(f)) and np.all(f == np.round(f)):
                f = f.astype(np.int64)
            else:
                raise TypeError(f"faces: expected integer indices, got dtype {f.dtype}")
        f = np.ascontiguousarray(f, dtype=np.int64)
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValueError(f"faces: indices must lie in [0, {v.shape[0] - 1}], got range [{f.min()}, {f.max()}]")
        self.vertices = np.ascontiguousarray(v)
        self.faces = f
        self.albedo = _checks.bounded(_checks.rgb(albedo, "albedo"), "albedo", _checks.MAX_RADIOMETRIC)
        self.pivot = self.vertices.mean(axis=0) if pivot is None else _checks.bounded(
            _checks.vec3(pivot, "pivot"), "pivot", _checks.MAX_COORD)
        self._bounds = (self.vertices.min(axis=0), self.vertices.max(axis=0))
        diag = float(np.linalg.norm(self._bounds[1] - self._bounds[0]))
        self.size = diag if diag > 0 else max(1.0, float(np.abs(self.vertices).max()))  # offsets scale with it
        self._bvh = None
        self._plane = False
        self._lock = threading.Lock()

    @classmethod
    def load(cls, path, albedo=(0.8, 0.8, 0.8), pivot=None, max_bytes: int = 2**31) -> "Mesh":
        """Loads a mesh file (obj, ply, stl, glb, off, ...) through trimesh; scenes are merged.

        Only the given file is read: its bytes are handed to trimesh without a
        resolver, so references to other files (OBJ material libraries, glTF
        external buffers) are not followed, and nothing in the file is executed.
        Files larger than ``max_bytes`` are refused.
        """
        import io

        import trimesh

        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ValueError(f"path: no such file: {path!r}")
        size = os.path.getsize(path)
        if size > max_bytes:
            raise ValueError(f"path: {path!r} is {size} bytes, more than max_bytes={max_bytes}")
        ext = os.path.splitext(path)[1].lower().lstrip(".")
        if not ext:
            raise ValueError(f"path: {path!r} has no extension to tell its format")
        with open(path, "rb") as f:
            data = f.read()
        try:
            loaded = trimesh.load(io.BytesIO(data), file_type=ext, force="mesh", process=False, resolver=None,
                                  allow_remote=False)
        except Exception as exc:
            raise ValueError(f"path: trimesh could not read {path!r}: {exc}") from exc
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) == 0:
            raise ValueError(f"path: {path!r} holds no triangle mesh")
        return cls(np.asarray(loaded.vertices), np.asarray(loaded.faces), albedo=albedo, pivot=pivot)

    @property
    def bvh(self):
        """The C++ BVH handle (built once, thread-safe)."""
        with self._lock:
            if self._bvh is None:
                from . import _tracer

                self._bvh = _tracer.MeshBVH(self.vertices, self.faces)
            return self._bvh

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Rest-frame bounding box (min, max)."""
        return self._bounds

    def plane(self):
        """(point, unit normal) of the rest-frame plane holding every vertex, or None if the mesh is not planar."""
        if self._plane is False:  # not computed yet (the scene analysis asks on every render)
            plane = None
            if self.bvh.is_planar:
                tri = self.vertices[self.faces]
                n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
                k = int(np.argmax(np.linalg.norm(n, axis=1)))
                plane = (tri[k, 0], n[k] / np.linalg.norm(n[k]))
            self._plane = plane
        return self._plane

    def __repr__(self):
        return f"Mesh(vertices={len(self.vertices)}, faces={len(self.faces)}, albedo={self.albedo.tolist()})"


# trimesh objects are accepted wherever a Mesh is; the converted Mesh (and
# its BVH) is kept while the trimesh lives and its arrays are unchanged.
_converted: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_converted_lock = threading.Lock()


def _fingerprint(tm) -> int:
    return hash((np.asarray(tm.vertices).tobytes(), np.asarray(tm.faces).tobytes()))


def as_mesh(obj, name: str = "mesh") -> Mesh:
    if isinstance(obj, Mesh):
        return obj
    try:
        import trimesh
    except ImportError:  # pragma: no cover
        trimesh = None
    if trimesh is not None and isinstance(obj, trimesh.Trimesh):
        key = _fingerprint(obj)
        with _converted_lock:
            hit = _converted.get(obj)
            if hit is not None and hit[0] == key:
                return hit[1]
            mesh = Mesh(np.asarray(obj.vertices), np.asarray(obj.faces))
            _converted[obj] = (key, mesh)
            return mesh
    raise TypeError(f"{name}: expected a torchigd.Mesh or trimesh.Trimesh, got {type(obj).__name__}")


def as_mesh_list(meshes) -> list[Mesh]:
    if isinstance(meshes, (list, tuple)):
        if len(meshes) == 0:
            raise ValueError("meshes: expected at least one mesh, got an empty list")
        return [as_mesh(m, f"meshes[{i}]") for i, m in enumerate(meshes)]
    return [as_mesh(meshes, "meshes")]


class PointLight:
    """An isotropic point light.

    Args:
        position: (3,) world position.
        intensity: radiant intensity, scalar or RGB, >= 0 (W/sr: radiance at
            distance d on a facing surface of albedo rho is rho/pi * I / d^2).
    """

    def __init__(self, position, intensity=1.0):
        self.position = _checks.bounded(_checks.vec3(position, "position"), "position", _checks.MAX_COORD)
        self.intensity = _checks.bounded(_checks.rgb(intensity, "intensity"), "intensity", _checks.MAX_RADIOMETRIC)

    def __repr__(self):
        return f"PointLight(position={self.position.tolist()}, intensity={self.intensity.tolist()})"


def as_light_list(lights) -> list[PointLight]:
    if lights is None:
        return []
    if isinstance(lights, PointLight):
        return [lights]
    if not isinstance(lights, (list, tuple)):
        raise TypeError(f"lights: expected a list of PointLight, got {type(lights).__name__}")
    for i, light in enumerate(lights):
        if not isinstance(light, PointLight):
            raise TypeError(f"lights[{i}]: expected a PointLight, got {type(light).__name__}")
    if len(lights) > 64:
        raise ValueError(f"lights: at most 64 point lights are supported, got {len(lights)}")
    return list(lights)
