"""Ray queries against posed meshes, outside rendering (debugging, tests)."""
from __future__ import annotations

import numpy as np

from . import _checks
from .camera import Camera
from .params import resolve
from .rendering import _paramset
from .scene import as_mesh_list


def intersect(meshes, origins, directions, params=None, threads=None) -> dict:
    """First hits of arbitrary rays against ``meshes`` placed by ``params``.

    Args:
        origins, directions: (N, 3) arrays; directions need not be normalised
            (``t`` is in units of their length).
    Returns:
        dict with "t" (N,) float64 (inf on a miss), "mesh" and "face" (N,) int32 (-1 on a miss).
    """
    from . import _tracer

    meshes = as_mesh_list(meshes)
    o = np.ascontiguousarray(_checks.float_array(origins, "origins", (None, 3)))
    d = np.ascontiguousarray(_checks.float_array(directions, "directions", (None, 3)))
    if o.shape != d.shape:
        raise ValueError(f"directions: expected shape {o.shape} like origins, got {d.shape}")
    if np.any(np.all(d == 0, axis=1)):
        raise ValueError("directions: contains zero vectors")
    threads = 0 if threads is None else _checks.positive_int(threads, "threads")
    cam = Camera(1, 1, 1.0, 1.0, 0.5, 0.5, np.eye(3), np.zeros(3))  # unused by the query
    r = resolve(params, meshes, [], cam)
    t, mesh, face = _tracer.intersect([m.bvh for m in meshes], _paramset(r.tensors()),
                                      np.stack([m.pivot for m in meshes]), threads, o, d)
    return {"t": t, "mesh": mesh, "face": face}
