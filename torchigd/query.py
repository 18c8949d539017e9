"""Ray queries against posed meshes, outside rendering (picking, depth probes, tests)."""
from __future__ import annotations

import numpy as np
import torch

from . import _checks, _op
from .camera import Camera
from .params import CAMERA_KEYS, LIGHT_KEYS, resolve
from .scene import as_mesh_list

F64 = torch.float64


def intersect(meshes, origins, directions, params=None, *, threads=None) -> dict:
    """First hits of arbitrary rays against ``meshes`` placed by ``params`` (mesh keys only).

    Args:
        origins, directions: (N, 3) arrays or tensors; directions need not be normalised
            (``t`` is in units of their length).
        params: "translation" / "rotation" (unbatched); they may require grad.

    Returns:
        dict of torch tensors: "t" (N,) (inf on a miss), "mesh" and "face" (N,) int64 (-1 on a
        miss), "barycentrics" (N, 2), "point" and "normal" (N, 3) (NaN on a miss). "point" is the
        hit point attached to its mesh, "normal" its unit face normal, and "t" the distance along
        the ray to the hit face's plane: all three are differentiable with respect to the pose
        (float64; ``t`` is exact in float64, not float32 as traced).
    """
    meshes = as_mesh_list(meshes)
    for k in (params or {}):
        if k in CAMERA_KEYS or k in LIGHT_KEYS:
            raise ValueError(f"params[{k!r}]: intersect places meshes only (no camera or lights)")
    o = torch.as_tensor(_checks.float_array(origins, "origins", (None, 3)), dtype=F64)
    d = torch.as_tensor(_checks.float_array(directions, "directions", (None, 3)), dtype=F64)
    if o.shape != d.shape:
        raise ValueError(f"directions: expected shape {tuple(o.shape)} like origins, got {tuple(d.shape)}")
    if bool((d == 0).all(dim=1).any()):
        raise ValueError("directions: contains zero vectors")
    threads = 0 if threads is None else _checks.positive_int(threads, "threads")
    cam = Camera(1, 1, 1.0, 1.0, 0.5, 0.5, np.eye(3), np.zeros(3))  # a placeholder: rays do not use it
    r = resolve(params, meshes, [], [cam])
    if r.batched:
        raise ValueError("params: intersect takes unbatched params")
    call = _op._Call(_op.Config(tuple(m._uid for m in meshes), (), 1, 1, 1, 2, ("rgb",), threads, "interior", 0.0,
                                "float64"), 0, r.tensors, r.textures, r.vertex_colors)
    t_f, mesh, face, bary = _op._tracer().intersect(call.bvhs(), call.arrays(), np.stack([m.pivot for m in meshes]),
                                                    threads, o.numpy(), d.numpy())
    mesh, face = torch.from_numpy(mesh).long(), torch.from_numpy(face).long()
    bary = torch.from_numpy(bary)
    hit = mesh >= 0
    R, t = r.tensors[0][0], r.tensors[1][0]
    n = len(o)
    point = torch.full((n, 3), float("nan"), dtype=F64)
    normal = torch.full((n, 3), float("nan"), dtype=F64)
    dist = torch.full((n,), float("inf"), dtype=F64)
    for m, mesh_obj in enumerate(meshes):
        sel = torch.nonzero(mesh == m).reshape(-1)
        if not len(sel):
            continue
        tri = torch.as_tensor(mesh_obj.vertices[mesh_obj.faces[face[sel].numpy()]], dtype=F64)  # (k, 3, 3)
        b1, b2 = bary[sel, 0:1], bary[sel, 1:2]
        x_rest = (1 - b1 - b2) * tri[:, 0] + b1 * tri[:, 1] + b2 * tri[:, 2]
        n_rest = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n_rest = n_rest / n_rest.norm(dim=1, keepdim=True)
        pivot = torch.tensor(mesh_obj.pivot, dtype=F64)
        xw = (x_rest - pivot) @ R[m].T + pivot + t[m]
        nw = n_rest @ R[m].T
        tw = ((xw - o[sel]) * nw).sum(1) / (d[sel] * nw).sum(1)
        point = point.index_put((sel,), xw)
        normal = normal.index_put((sel,), nw)
        dist = dist.index_put((sel,), tw)
    return {"t": dist, "mesh": torch.where(hit, mesh, -1), "face": torch.where(hit, face, -1),
            "barycentrics": torch.where(hit[:, None], bary, torch.zeros_like(bary)), "point": point, "normal": normal}
