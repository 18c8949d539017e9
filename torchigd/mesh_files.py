"""Mesh files and trimesh objects to ``torchigd.Mesh``, with their appearance
(UV textures, vertex and face colours, normals). Only the given file is
read, plus, for an OBJ, the material files and images it names inside its
own folder; nothing in a file is executed."""
from __future__ import annotations

import io
import os

import numpy as np

_NO_COLOR_KINDS = (None,)


class _FolderResolver:
    """A trimesh resolver that reads files only from inside one folder (no
    absolute paths, no ``..``, no symlink escapes), each at most max_bytes.
    What it refuses is remembered, so that the load can say so."""

    def __init__(self, folder: str, max_bytes: int):
        self.folder = os.path.realpath(folder)
        self.max_bytes = max_bytes
        self.refused = []

    def get(self, name: str):
        name = str(name).replace("\\", "/")
        parts = [p for p in name.split("/") if p not in ("", ".")]
        full = os.path.realpath(os.path.join(self.folder, *parts))
        if os.path.isabs(name) or ".." in parts or os.path.commonpath([self.folder, full]) != self.folder:
            self.refused.append(f"{name!r} lies outside the mesh's folder")
            raise FileNotFoundError(name)
        if not os.path.isfile(full):
            raise FileNotFoundError(name)
        size = os.path.getsize(full)
        if size > self.max_bytes:
            self.refused.append(f"{name!r} is {size} bytes, more than max_bytes={self.max_bytes}")
            raise FileNotFoundError(name)
        with open(full, "rb") as f:
            return f.read()

    def keys(self):
        return []

    def namespaced(self, namespace):
        raise FileNotFoundError(namespace)

    def write(self, name, data):
        raise PermissionError("torchigd does not write through a resolver")

    def __getitem__(self, key):
        return self.get(key)

    def __contains__(self, key):
        try:
            self.get(key)
            return True
        except FileNotFoundError:
            return False


def load_mesh(cls, path, *, albedo, pivot, texture, texture_filter, smooth, max_bytes):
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
    resolver = _FolderResolver(os.path.dirname(os.path.abspath(path)), max_bytes) if ext == "obj" else None
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=ext, process=False, resolver=resolver, allow_remote=False)
    except Exception as exc:
        raise ValueError(f"path: trimesh could not read {path!r}: {exc}") from exc
    if resolver is not None and resolver.refused:
        raise ValueError(f"path: {path!r} refers to files that were not read: {'; '.join(resolver.refused)}")
    if isinstance(loaded, trimesh.Scene):
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not parts:
            raise ValueError(f"path: {path!r} holds no triangle mesh")
        loaded = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) == 0:
        raise ValueError(f"path: {path!r} holds no triangle mesh")
    return from_trimesh(cls, loaded, albedo=albedo, pivot=pivot, texture=texture, texture_filter=texture_filter,
                        smooth=smooth)


def _image_of(material):
    """The base-colour image of a trimesh material, and its colour factor (linear RGB, or None)."""
    image = getattr(material, "baseColorTexture", None)
    factor = getattr(material, "baseColorFactor", None)
    if image is None and hasattr(material, "image"):
        image = material.image
    if factor is not None:
        factor = np.asarray(factor, dtype=np.float64).reshape(-1)[:3]
        factor = factor / 255.0 if factor.max() > 1 else factor
    elif getattr(material, "diffuse", None) is not None and image is None:
        factor = np.asarray(material.diffuse, dtype=np.float64).reshape(-1)[:3] / 255.0  # an MTL Kd
    return image, factor


def from_trimesh(cls, tm, *, albedo=None, pivot=None, texture=None, texture_filter="bilinear", smooth=None):
    """A Mesh from a trimesh.Trimesh, with its visual: TextureVisuals (uv, base-colour image and
    factor), ColorVisuals (vertex or face colours, sRGB 8-bit decoded to linear) and file normals."""
    import trimesh

    kw = dict(texture_filter=texture_filter)
    visual = tm.visual
    factor = None
    if isinstance(visual, trimesh.visual.TextureVisuals):
        image, factor = _image_of(visual.material) if visual.material is not None else (None, None)
        uv = getattr(visual, "uv", None)
        image = texture if texture is not None else image
        if image is not None and uv is not None and len(uv) == len(tm.vertices):
            kw.update(uv=np.asarray(uv, dtype=np.float64), texture=image)
        elif texture is not None:
            raise ValueError("texture: the mesh has no uv coordinates to map it with")
    elif texture is not None:
        raise ValueError("texture: the mesh has no uv coordinates to map it with")
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind not in _NO_COLOR_KINDS:
        if visual.kind == "vertex":
            kw["vertex_colors"] = np.asarray(visual.vertex_colors)[:, :3]
        elif visual.kind == "face":
            kw["face_colors"] = np.asarray(visual.face_colors)[:, :3]
    if "vertex_normals" in tm._cache and smooth is not False:
        kw["normals"] = np.asarray(tm.vertex_normals, dtype=np.float64)
    if albedo is None and factor is not None:
        albedo = factor
    return cls(np.asarray(tm.vertices), np.asarray(tm.faces), albedo=albedo, pivot=pivot, smooth=smooth, **kw)
