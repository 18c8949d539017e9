"""Scene description: triangle meshes (with their appearance) and lights."""
from __future__ import annotations

import itertools
import threading
import weakref

import numpy as np
import torch

from . import _checks

TEXTURE_FILTERS = ("bilinear", "nearest")
_uids = itertools.count(1)
_by_uid: "weakref.WeakValueDictionary[int, Mesh]" = weakref.WeakValueDictionary()


def _frozen(a: np.ndarray, dtype=None) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=dtype)
    a.setflags(write=False)
    return a


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] to linear radiance (IEC 61966-2-1)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def texture_array(texture, name: str = "texture") -> np.ndarray:
    """A texture as an (H, W, 3) float64 linear-RGB array: from a float array or tensor (linear,
    kept as is), an 8-bit array or PIL image (sRGB, decoded to linear), or an image file path."""
    import os

    if isinstance(texture, (str, os.PathLike)):
        from PIL import Image

        path = os.fspath(texture)
        if not os.path.isfile(path):
            raise ValueError(f"{name}: no such file: {path!r}")
        try:
            with Image.open(path) as im:
                texture = np.asarray(im.convert("RGB"))
        except Exception as exc:
            raise ValueError(f"{name}: could not read the image {path!r}: {exc}") from exc
    elif type(texture).__module__.startswith("PIL"):
        texture = np.asarray(texture.convert("RGB"))
    if isinstance(texture, torch.Tensor) and texture.requires_grad:
        raise ValueError(f"{name}: a texture that requires grad goes in params['texture'], not in the Mesh")
    arr = _checks.to_numpy(texture, name)
    if arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[..., :3]
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name}: expected an (H, W, 3) RGB image, got shape {tuple(arr.shape)}")
    if arr.dtype == np.uint8:
        arr = srgb_to_linear(arr / 255.0)
    arr = _checks.float_array(arr, name)
    if np.any(arr < 0):
        raise ValueError(f"{name}: colours must be non-negative")
    return _frozen(arr, np.float64)


class Mesh:
    """A rigid triangle mesh and what its surface looks like.

    Args:
        vertices: (V, 3) float rest positions (numpy or torch; vertex gradients are not
            supported: a mesh is rigid, move it with params["translation"] / ["rotation"]).
        faces: (F, 3) integer vertex indices.
        albedo: scalar or RGB Lambertian reflectance; with a texture or colours it multiplies them
            (default 0.8 grey alone, 1 with a texture or colours).
        pivot: (3,) centre of rotation in the rest frame; default: centroid of the vertices.
            ``pivot=(0, 0, 0)`` gives the usual pose x' = R x + t.
        uv: (V, 2) per vertex or (F, 3, 2) per face corner, OpenGL/OBJ convention ((0, 0) is
            the bottom-left corner of the texture image).
        texture: (Ht, Wt, 3) linear float array or tensor, an 8-bit image (sRGB, decoded to
            linear) or an image path; needs ``uv``. Wraps around (repeat). Rendering reads it in float32
            (pass it as ``params['texture']`` for float64 texels, and for their gradients).
        texture_filter: "bilinear" (default, as OpenGL's GL_LINEAR between texel centres) or "nearest".
        vertex_colors: (V, 3) linear RGB, interpolated across faces (8-bit values are sRGB-decoded).
        face_colors: (F, 3) linear RGB, one per face.
        normals: shading normals, (V, 3) per vertex or (F, 3, 3) per corner (default: from the
            faces, angle-weighted over positions, when ``smooth``).
        smooth: interpolate the shading normal across faces (default: True when ``normals``
            are given). Visibility, the area Jacobian and the boundary terms keep the flat faces.

    At most one of texture, vertex_colors and face_colors. Its pose is set per
    render through ``params``: ``x_world = R (x - pivot) + pivot + t``. The
    arrays are read-only: the Embree BVH (built on first use), bounds and pivot
    are computed from them once. Meshes pickle (the BVH is rebuilt on first use).
    """

    def __init__(self, vertices, faces, albedo=None, pivot=None, *, uv=None, texture=None, texture_filter="bilinear",
                 vertex_colors=None, face_colors=None, normals=None, smooth=None):
        if isinstance(vertices, torch.Tensor) and vertices.requires_grad:
            raise ValueError("vertices: vertex gradients are not supported (meshes are rigid); differentiate "
                             "params['translation'] / params['rotation'] instead, or pass vertices.detach()")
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
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValueError(f"faces: indices must lie in [0, {v.shape[0] - 1}], got range [{f.min()}, {f.max()}]")
        self.vertices = _frozen(v)
        self.faces = _frozen(f, np.int64)
        V, F = len(v), len(f)
        sources = [n for n, x in (("texture", texture), ("vertex_colors", vertex_colors), ("face_colors", face_colors))
                   if x is not None]
        if len(sources) > 1:
            raise ValueError(f"{', '.join(sources)}: give one colour source per mesh (they would multiply)")
        self.corner_uv = None if uv is None else _frozen(self._corners(uv, 2, "uv"), np.float32)
        self.texture = None if texture is None else texture_array(texture)
        if self.texture is not None and self.corner_uv is None:
            raise ValueError("texture: a texture needs uv coordinates (uv=...)")
        if not isinstance(texture_filter, str) or texture_filter not in TEXTURE_FILTERS:
            raise ValueError(f"texture_filter: expected one of {list(TEXTURE_FILTERS)}, got {texture_filter!r}")
        self.texture_filter = texture_filter
        self.vertex_colors = None if vertex_colors is None else _frozen(self._colors(vertex_colors, V, "vertex_colors"))
        self.face_colors = None if face_colors is None else _frozen(self._colors(face_colors, F, "face_colors"),
                                                                    np.float32)
        default_albedo = 1.0 if sources else 0.8
        self.albedo = _frozen(_checks.bounded(_checks.rgb(default_albedo if albedo is None else albedo, "albedo"),
                                              "albedo", _checks.MAX_RADIOMETRIC))
        self.pivot = _frozen(self.vertices.mean(axis=0) if pivot is None else _checks.bounded(
            _checks.vec3(pivot, "pivot"), "pivot", _checks.MAX_COORD))
        if smooth is not None and not isinstance(smooth, (bool, np.bool_)):
            raise TypeError(f"smooth: expected True or False, got {smooth!r}")
        self.smooth = bool(normals is not None if smooth is None else smooth)
        self._normals = None if normals is None else self._corners(normals, 3, "normals")
        if self._normals is not None:
            n = np.linalg.norm(self._normals, axis=-1, keepdims=True)
            if np.any(n == 0):
                raise ValueError("normals: contains zero vectors")
            self._normals = _frozen(self._normals / n, np.float32)
        self._corner_normals = None
        self._albedo_t = torch.tensor(self.albedo, dtype=torch.float64)  # the render path reads torch, not numpy
        self._bounds = (self.vertices.min(axis=0), self.vertices.max(axis=0))
        lo, hi = self._bounds
        self._box = _frozen(np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]),
                            np.float64)
        diag = float(np.linalg.norm(self._bounds[1] - self._bounds[0]))
        self.size = diag if diag > 0 else max(1.0, float(np.abs(self.vertices).max()))  # offsets scale with it
        self._bvh = None
        self._plane = False
        self._lock = threading.Lock()
        self._register()

    def _register(self):
        self._uid = next(_uids)
        _by_uid[self._uid] = self

    def _corners(self, values, k, name) -> np.ndarray:
        """(F, 3, k) per-corner values from (V, k) per vertex or (F, 3, k) per corner."""
        a = _checks.float_array(values, name)
        V, F = len(self.vertices), len(self.faces)
        if a.shape == (V, k):
            return a[self.faces]
        if a.shape == (F, 3, k):
            return a
        raise ValueError(f"{name}: expected ({V}, {k}) per vertex or ({F}, 3, {k}) per face corner, got {tuple(a.shape)}")

    @staticmethod
    def _colors(values, n, name) -> np.ndarray:
        a = _checks.to_numpy(values, name)
        if a.ndim == 2 and a.shape[1] == 4:
            a = a[:, :3]
        if a.dtype == np.uint8:
            a = srgb_to_linear(a / 255.0)
        a = _checks.float_array(a, name, (n, 3))
        if np.any(a < 0):
            raise ValueError(f"{name}: colours must be non-negative")
        return _checks.bounded(a, name, _checks.MAX_RADIOMETRIC)

    @classmethod
    def load(cls, path, albedo=None, pivot=None, *, texture=None, texture_filter="bilinear", smooth=None,
             max_bytes: int = 2**31) -> "Mesh":
        """Loads a mesh file (obj, ply, stl, glb, off, ...) through trimesh, with its appearance.

        OBJ: ``vt``/``vn`` and the ``mtllib``'s ``map_Kd`` / ``Kd``, read only
        from the OBJ's own folder (no absolute paths, no ``..``), each file at
        most ``max_bytes``; glTF binary (.glb): embedded baseColorTexture,
        baseColorFactor and vertex colours; PLY: vertex colours. ``texture=``
        supplies or overrides the image (Spot's OBJ has no MTL). Nothing in a
        file is executed; unreadable files raise ``ValueError: path: ...``.
        """
        from .mesh_files import load_mesh

        return load_mesh(cls, path, albedo=albedo, pivot=pivot, texture=texture, texture_filter=texture_filter,
                         smooth=smooth, max_bytes=max_bytes)

    @property
    def bvh(self):
        """The C++ BVH handle (built once, thread-safe)."""
        with self._lock:
            if self._bvh is None:
                from . import _tracer

                self._bvh = _tracer.MeshBVH(self.vertices, self.faces)
            return self._bvh

    @property
    def corner_normals(self):
        """(F, 3, 3) unit shading normals (float32) when ``smooth``, else None. Computed once
        from the faces when none were given: angle-weighted over welded positions, so UV seams
        and unwelded files shade smoothly."""
        if not self.smooth:
            return None
        if self._normals is not None:
            return self._normals
        if self._corner_normals is None:
            self._corner_normals = _frozen(_angle_weighted_normals(self.vertices, self.faces, self.bvh.welded_ids),
                                           np.float32)
        return self._corner_normals

    def _kernel_texture(self):
        """The texture as the kernels read a mesh's own: float32 (half the memory traffic of
        float64 per texel lookup; 8-bit sources need far less precision), cached per array."""
        if self.texture is None:
            return None
        if getattr(self, "_texture32_of", None) is not self.texture:
            self._texture32 = np.ascontiguousarray(self.texture, dtype=np.float32)
            self._texture32_of = self.texture
        return self._texture32

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Rest-frame bounding box (min, max)."""
        return self._bounds

    def box_corners(self) -> np.ndarray:
        """(8, 3) corners of the rest-frame bounding box (read-only)."""
        return self._box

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

    @property
    def appearance(self) -> str:
        """What colours the surface: "texture", "vertex_colors", "face_colors" or "albedo"."""
        for name in ("texture", "vertex_colors", "face_colors"):
            if getattr(self, name) is not None:
                return name
        return "albedo"

    def __getstate__(self):
        state = dict(self.__dict__)
        # the float32 copy and the kernels' Look are remade on use
        for k in ("_bvh", "_lock", "_uid", "_texture32", "_texture32_of", "_look_kept"):
            state.pop(k, None)
        state["_plane"] = False
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        for k, v in list(self.__dict__.items()):
            if isinstance(v, np.ndarray):
                v.setflags(write=False)
        self._bvh = None
        self._lock = threading.Lock()
        self._register()

    def __repr__(self):
        look = self.appearance + (", smooth" if self.smooth else "")
        return (f"Mesh(vertices={len(self.vertices)}, faces={len(self.faces)}, albedo={self.albedo.tolist()}, "
                f"{look})")


def _angle_weighted_normals(vertices, faces, welded) -> np.ndarray:
    """Per-corner normals: at each welded position, the faces' unit normals weighted by their corner angles."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    acc = np.zeros((int(welded.max()) + 1, 3))
    for k in range(3):
        a, b = tri[:, (k + 1) % 3] - tri[:, k], tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        angle = np.arccos(np.clip(cos, -1, 1))
        np.add.at(acc, welded[faces[:, k]], angle[:, None] * n)
    corner = acc[welded[faces]]
    length = np.linalg.norm(corner, axis=-1, keepdims=True)
    face_n = np.repeat(n[:, None, :], 3, axis=1)
    return np.where(length > 1e-12, corner / np.maximum(length, 1e-300), face_n)


def mesh_by_uid(uid: int) -> Mesh:
    """The Mesh an id refers to (the ops reference meshes by id)."""
    mesh = _by_uid.get(uid)
    if mesh is None:
        raise ValueError(f"meshes: mesh {uid} no longer exists")
    return mesh


# trimesh objects are accepted wherever a Mesh is; the converted Mesh (and
# its BVH) is kept while the trimesh lives and its arrays are unchanged.
_converted: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_converted_lock = threading.Lock()


def _fingerprint(tm):
    # trimesh's own content hashes: cached, recomputed only after an edit of its arrays
    return tm._data.__hash__(), hash(tm.visual)


def as_mesh(obj, name: str = "mesh") -> Mesh:
    if isinstance(obj, Mesh):
        return obj
    try:
        import trimesh
    except ImportError:  # pragma: no cover
        trimesh = None
    if trimesh is not None and isinstance(obj, trimesh.Trimesh):
        from .mesh_files import from_trimesh

        key = _fingerprint(obj)
        with _converted_lock:
            hit = _converted.get(obj)
            if hit is not None and hit[0] == key:
                return hit[1]
        mesh = from_trimesh(Mesh, obj)
        with _converted_lock:
            _converted[obj] = (key, mesh)
        return mesh
    raise TypeError(f"{name}: expected a torchigd.Mesh or trimesh.Trimesh, got {type(obj).__name__}")


def as_mesh_list(meshes) -> list[Mesh]:
    if isinstance(meshes, (list, tuple)):
        if len(meshes) == 0:
            raise ValueError("meshes: expected at least one mesh, got an empty list")
        return [as_mesh(m, f"meshes[{i}]") for i, m in enumerate(meshes)]
    return [as_mesh(meshes, "meshes")]


def _light_tensors(vector, intensity):
    """(vector, intensity) as float64 tensors: the render path reads torch, not numpy."""
    return torch.tensor(vector, dtype=torch.float64), torch.tensor(intensity, dtype=torch.float64)


class PointLight:
    """An isotropic point light.

    Args:
        position: (3,) world position.
        intensity: radiant intensity, scalar or RGB, >= 0 (radiance at distance d on a facing
            surface of albedo rho is rho/pi * I / d^2).
    """

    kind = 0

    def __init__(self, position, intensity=1.0):
        self.position = _frozen(_checks.bounded(_checks.vec3(position, "position"), "position", _checks.MAX_COORD))
        self.intensity = _frozen(_checks.bounded(_checks.rgb(intensity, "intensity"), "intensity",
                                                 _checks.MAX_RADIOMETRIC))
        self._t = _light_tensors(self.position, self.intensity)

    @property
    def vector(self) -> np.ndarray:
        return self.position

    def __repr__(self):
        return f"PointLight(position={self.position.tolist()}, intensity={self.intensity.tolist()})"


class DirectionalLight:
    """A light at infinity (the sun), with shadows.

    Args:
        direction: (3,) the direction in which the light travels (from the light into the scene,
            as Mitsuba's ``directional`` emitter); need not be unit length.
        intensity: irradiance on a surface facing it, scalar or RGB, >= 0 (a Lambertian surface
            sends rho/pi * intensity * cos(theta)).
    """

    kind = 1

    def __init__(self, direction, intensity=1.0):
        d = _checks.vec3(direction, "direction")
        if not np.linalg.norm(d) > 0:
            raise ValueError("direction: must be a non-zero vector")
        self.direction = _frozen(d / np.linalg.norm(d))
        self.intensity = _frozen(_checks.bounded(_checks.rgb(intensity, "intensity"), "intensity",
                                                 _checks.MAX_RADIOMETRIC))
        self._t = _light_tensors(self.direction, self.intensity)

    @property
    def vector(self) -> np.ndarray:
        return self.direction

    def __repr__(self):
        return f"DirectionalLight(direction={self.direction.tolist()}, intensity={self.intensity.tolist()})"


class AmbientLight:
    """An unoccluded uniform environment of radiance ``intensity`` (scalar or RGB): a
    Lambertian surface sends albedo * intensity, whatever its orientation (no shadows)."""

    kind = 2

    def __init__(self, intensity=1.0):
        self.intensity = _frozen(_checks.bounded(_checks.rgb(intensity, "intensity"), "intensity",
                                                 _checks.MAX_RADIOMETRIC))
        self._t = _light_tensors(np.zeros(3), self.intensity)

    @property
    def vector(self) -> np.ndarray:
        return np.zeros(3)

    def __repr__(self):
        return f"AmbientLight(intensity={self.intensity.tolist()})"


LIGHT_TYPES = (PointLight, DirectionalLight, AmbientLight)


def as_light_list(lights) -> list:
    if lights is None:
        return []
    if isinstance(lights, LIGHT_TYPES):
        return [lights]
    if not isinstance(lights, (list, tuple)):
        raise TypeError(f"lights: expected a light or a list of PointLight / DirectionalLight / AmbientLight, "
                        f"got {type(lights).__name__}")
    for i, light in enumerate(lights):
        if not isinstance(light, LIGHT_TYPES):
            raise TypeError(f"lights[{i}]: expected a PointLight, DirectionalLight or AmbientLight, "
                            f"got {type(light).__name__}")
    if len(lights) > 64:
        raise ValueError(f"lights: at most 64 lights are supported, got {len(lights)}")
    return list(lights)
