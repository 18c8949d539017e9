"""Which gradient terms a scene needs (METHOD.md section 4), and why.

The interior term is exact when nothing but the (constant) background lies
behind a moving silhouette and no moving shadow edge falls on a visible
surface. Two boundary terms cover the rest:

- ``primary``: occlusion boundaries seen from the camera (an object in front
  of a wall, two objects overlapping, a bunny's ear crossing its body, and
  the curve where two meshes pass through each other);
- ``shadow``: shadow edges of point lights on visible receivers.

``terms="auto"`` turns each on only when the scene can have it, judged
conservatively from bounding spheres and mesh convexity; ``"interior"``,
``"primary"``, ``"shadow"`` (the interior plus that one term) and ``"all"``
override the choice. ``explain`` reports the decision.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

TERMS = ("auto", "interior", "primary", "shadow", "all")
_MESH_POSE = ("R", "t")
_CAMERA_POSE = ("cam_R", "cam_t")


@dataclass
class TermChoice:
    primary: bool
    shadow: bool
    reasons: list = field(default_factory=list)
    # per mesh: whether its contour edges are sampled (None: every mesh)
    primary_meshes: list | None = None
    shadow_meshes: list | None = None
    # mesh pairs (i, j) whose intersection curves are sampled (part of the primary term)
    intersections: list = field(default_factory=list)

    @property
    def names(self) -> list:
        return ["interior"] + [n for n, on in (("primary", self.primary), ("shadow", self.shadow)) if on]


def check_terms(terms) -> str:
    if not isinstance(terms, str) or terms not in TERMS:
        raise ValueError(f"terms: expected one of {list(TERMS)}, got {terms!r}")
    return terms


def differentiated(tensor: torch.Tensor) -> bool:
    """Whether a gradient (reverse or forward mode) will flow through ``tensor``."""
    import torch.autograd.forward_ad as fwAD

    if tensor.requires_grad:
        return True
    return getattr(fwAD, "_current_level", -1) >= 0 and fwAD.unpack_dual(tensor).tangent is not None


def _placed(meshes, R, t):
    """Per mesh at its current pose: world bounding sphere (centre, radius),
    world bounding-box corners, and for a planar mesh its world plane (point, normal)."""
    out = []
    for m, Rm, tm in zip(meshes, R, t):
        lo, hi = m.bounds()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        world = (corners - m.pivot) @ Rm.T + m.pivot + tm
        centre = world.mean(axis=0)
        plane = m.plane()
        if plane is not None:
            plane = (Rm @ (plane[0] - m.pivot) + m.pivot + tm, Rm @ plane[1])
        out.append(((centre, float(np.linalg.norm(world - centre, axis=1).max())), world, plane))
    return out


def boxes_overlap(a, b) -> bool:
    """Whether the world bounding boxes (corner arrays) of two placed meshes overlap."""
    return bool(np.all(a.min(axis=0) <= b.max(axis=0)) and np.all(b.min(axis=0) <= a.max(axis=0)))


def overlap_seen_from(eye, a, b) -> bool:
    """Whether spheres a and b can overlap as seen from the point ``eye`` (conservative)."""
    (ca, ra), (cb, rb) = a, b
    da, db = ca - eye, cb - eye
    la, lb = float(np.linalg.norm(da)), float(np.linalg.norm(db))
    if la <= ra or lb <= rb:
        return True
    cos = float(np.dot(da, db)) / (la * lb)
    angle = math.acos(max(-1.0, min(1.0, cos)))
    return angle < math.asin(min(1.0, ra / la)) + math.asin(min(1.0, rb / lb))


def can_hide(eye, front, back) -> bool:
    """Whether mesh ``front`` can lie between ``eye`` and part of mesh ``back``
    (conservative): their spheres overlap as seen from the eye, ``front`` is
    not wholly farther than ``back``, and if ``front`` is planar, ``back`` is
    not wholly on the eye's side of its plane."""
    (sf, _, plane), (sb, corners_b, _) = front, back
    if not overlap_seen_from(eye, sf, sb):
        return False
    (cf, rf), (cb, rb) = sf, sb
    if np.linalg.norm(cf - eye) - rf > np.linalg.norm(cb - eye) + rb:
        return False
    if plane is not None:
        p0, n = plane
        eye_side = float(np.dot(n, eye - p0))
        back_sides = (corners_b - p0) @ n  # signed distances of back's bounding-box corners
        if eye_side != 0 and bool(np.all(back_sides * math.copysign(1.0, eye_side) > 0)):
            return False  # back lies wholly on the eye's side of the plane
    return True


def choose(terms, meshes, lights, cam_centre, tensors, moving) -> TermChoice:
    """The terms to compute. ``tensors``: the resolved R, t, light_pos (numpy);
    ``moving``: the set of resolved keys that are differentiated."""
    if terms == "interior":
        return TermChoice(False, False, ["terms='interior': boundary terms switched off"])
    R, t, light_pos = tensors
    M = len(meshes)
    if terms in ("all", "primary", "shadow"):
        shadow = terms != "primary" and bool(lights)
        placed = _placed(meshes, R, t)
        crossing = [] if terms == "shadow" else [(i, j) for i in range(M) for j in range(i + 1, M)
                                                 if boxes_overlap(placed[i][1], placed[j][1])]
        return TermChoice(terms != "shadow", shadow, [f"terms={terms!r}: chosen by the caller"]
                          + ([] if lights or terms == "primary" else ["no lights: no shadow edges"]),
                          intersections=crossing)
    mesh_moves = any(k in moving for k in _MESH_POSE)
    geometry_moves = mesh_moves or any(k in moving for k in _CAMERA_POSE)
    lights_move = "light_pos" in moving
    if not (geometry_moves or lights_move):
        return TermChoice(False, False, ["no pose or light position is differentiated: boundaries do not move"])
    placed = _placed(meshes, R, t)
    concave = [i for i, m in enumerate(meshes) if not (m.bvh.is_convex or m.bvh.is_planar)]
    reasons = []

    def hiders(eye):
        """Meshes that can hide another (or themselves) seen from eye, and the pairs (front, back)."""
        pairs = [(i, j) for i in range(M) for j in range(M) if i != j and can_hide(eye, placed[i], placed[j])]
        return [i in concave or any(p[0] == i for p in pairs) for i in range(M)], pairs

    primary, primary_meshes, crossing = False, None, []
    if geometry_moves:
        primary_meshes, pairs = hiders(cam_centre)
        primary = any(primary_meshes)
        reasons += [f"primary: mesh {i} is not convex, it can hide parts of itself" for i in concave]
        reasons += [f"primary: mesh {i} can hide mesh {j} in the view" for i, j in pairs]
        if mesh_moves:  # a curve where two meshes meet moves with neither; the camera alone moves it like both
            crossing = [(i, j) for i in range(M) for j in range(i + 1, M) if boxes_overlap(placed[i][1], placed[j][1])]
            reasons += [f"primary: meshes {i} and {j} may pass through each other (their boxes overlap): "
                        "their intersection curve is sampled" for i, j in crossing]
        if not (primary or crossing):
            reasons.append("primary: off, only the constant background lies behind every silhouette "
                           "(the interior term is exact there)")
    else:
        reasons.append("primary: off, no mesh or camera pose is differentiated")

    shadow, shadow_meshes = False, None
    if not lights:
        reasons.append("shadow: off, no lights")
    elif not (mesh_moves or lights_move):
        reasons.append("shadow: off, only the camera moves (shadows stay on their receivers)")
    else:
        shadow_meshes = [False] * M
        for li, p in enumerate(light_pos):
            casters, pairs = hiders(p)
            shadow_meshes = [a or b for a, b in zip(shadow_meshes, casters)]
            reasons += [f"shadow: light {li}, mesh {i} is not convex, it can shadow itself" for i in concave]
            reasons += [f"shadow: light {li}, mesh {i} can shadow mesh {j}" for i, j in pairs]
        shadow = any(shadow_meshes)
        if not shadow:
            reasons.append("shadow: off, no mesh can cast a shadow on another or on itself")
    return TermChoice(primary or bool(crossing), shadow, reasons,
                      primary_meshes if primary else [False] * M, shadow_meshes if shadow else None, crossing)
