"""Which gradient terms a scene needs (METHOD.md section 4), and why.

The interior term is exact when nothing but the (constant) background lies
behind a moving silhouette, no two meshes pass through each other, and no
moving shadow edge falls on a visible surface. Two boundary terms cover the rest:

- ``primary``: occlusion boundaries seen from the camera (an object in front
  of a wall, two objects overlapping, a bunny's ear crossing its body, and
  the curve where two meshes pass through each other); every output needs
  it (rgb, mask, depth, normal, uv: the occluded surface's value against
  the background is what the interior term gets wrong);
- ``shadow``: shadow edges of point and directional lights on visible
  receivers; only rgb has shadows.

``terms="auto"`` turns each on only when the scene can have it, judged
conservatively from bounding spheres, boxes and mesh topology (the same
welded edges the boundary sampler uses); ``"interior"``, ``"primary"``,
``"shadow"`` (the interior plus that one term) and ``"all"`` override the
choice. ``choose`` is the one decision: render's backward and jvp and
``explain`` all call it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

TERMS = ("auto", "interior", "primary", "shadow", "all")
MESH_POSE = ("R", "t")
CAMERA_POSE = ("cam_R", "cam_t")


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


def _placed(meshes, R, t):
    """Per mesh at its current pose: world bounding sphere (centre, radius),
    world bounding-box corners, and for a planar mesh its world plane (point, normal)."""
    out = []
    for m, Rm, tm in zip(meshes, R, t):
        world = (m.box_corners() - m.pivot) @ Rm.T + m.pivot + tm
        centre = world.mean(axis=0)
        plane = m.plane()
        if plane is not None:
            plane = (Rm @ (plane[0] - m.pivot) + m.pivot + tm, Rm @ plane[1])
        out.append(((centre, float(np.linalg.norm(world - centre, axis=1).max())), world, plane))
    return out


def boxes_overlap(a, b) -> bool:
    """Whether the world bounding boxes (corner arrays) of two placed meshes overlap."""
    return bool(np.all(a.min(axis=0) <= b.max(axis=0)) and np.all(b.min(axis=0) <= a.max(axis=0)))


class Viewpoint:
    """Where silhouettes are seen from: a point (camera, point light) or a direction (directional light)."""

    def __init__(self, point=None, direction=None):
        self.point = None if point is None else np.asarray(point, float)
        self.direction = None if direction is None else np.asarray(direction, float) / np.linalg.norm(direction)

    def toward(self, x):
        """Unit vector from the viewpoint toward x, and the distance along it (inf for a direction)."""
        if self.point is None:
            return self.direction, math.inf
        d = x - self.point
        n = float(np.linalg.norm(d))
        return (d / n if n > 0 else d), n

    def depth(self, x) -> float:
        """Distance from the viewpoint (along the direction, for a directional light)."""
        if self.point is None:
            return float(np.dot(x, self.direction))
        return float(np.linalg.norm(x - self.point))

    def side(self, p0, n) -> float:
        """Which side of the plane (p0, n) the viewpoint is on: sign of n . (eye - p0); for a direction, of -n . d."""
        return float(np.dot(n, self.point - p0)) if self.point is not None else -float(np.dot(n, self.direction))


def overlap_seen_from(view: Viewpoint, a, b) -> bool:
    """Whether spheres a and b can overlap as seen from the viewpoint (conservative)."""
    (ca, ra), (cb, rb) = a, b
    if view.point is None:  # parallel projection along the direction
        d = view.direction
        off = (cb - ca) - np.dot(cb - ca, d) * d
        return float(np.linalg.norm(off)) < ra + rb
    da, db = ca - view.point, cb - view.point
    la, lb = float(np.linalg.norm(da)), float(np.linalg.norm(db))
    if la <= ra or lb <= rb:
        return True
    cos = float(np.dot(da, db)) / (la * lb)
    angle = math.acos(max(-1.0, min(1.0, cos)))
    return angle < math.asin(min(1.0, ra / la)) + math.asin(min(1.0, rb / lb))


def can_hide(view: Viewpoint, front, back) -> bool:
    """Whether mesh ``front`` can lie between the viewpoint and part of mesh
    ``back`` (conservative): their spheres overlap as seen from it, ``front``
    is not wholly farther than ``back``, and if ``front`` is planar, ``back``
    is not wholly on the viewpoint's side of its plane."""
    (sf, _, plane), (sb, corners_b, _) = front, back
    if not overlap_seen_from(view, sf, sb):
        return False
    (cf, rf), (cb, rb) = sf, sb
    if view.depth(cf) - rf > view.depth(cb) + rb:
        return False
    if plane is not None:
        p0, n = plane
        eye_side = view.side(p0, n)
        back_sides = (corners_b - p0) @ n  # signed distances of back's bounding-box corners
        if eye_side != 0 and bool(np.all(back_sides * math.copysign(1.0, eye_side) > 0)):
            return False  # back lies wholly on the viewpoint's side of the plane
    return True


def choose(terms, meshes, lights, cameras, R, t, moving, rgb=True) -> TermChoice:
    """The terms to compute.

    Args:
        lights: (index, kind, vector) per light and batch element (kind 0 point: its position,
            1 directional: its direction, 2 ambient).
        cameras: camera centres (one per view and batch element: the choice covers them all).
        R, t: per pose (batch element) the resolved (M, 3, 3) and (M, 3) arrays (a list of them).
        moving: the resolved keys (R, t, light_vec, cam_R, cam_t, ...) that are differentiated.
        rgb: whether rgb is among the outputs (only it has shadows).
    """
    M = len(meshes)
    if terms == "interior":
        return TermChoice(False, False, ["terms='interior': boundary terms switched off"])
    casting = [(i, kind, vec) for i, kind, vec in lights if kind in (0, 1)]
    # where the meshes are: only pairs of meshes use it (one mesh can hide or cross no other)
    placements = [_placed(meshes, Rb, tb) for Rb, tb in zip(R, t)] if M > 1 else []
    if terms in ("all", "primary", "shadow"):
        shadow = terms != "primary" and bool(casting) and rgb
        crossing = [] if terms == "shadow" else sorted({(i, j) for placed in placements for i in range(M)
                                                        for j in range(i + 1, M) if boxes_overlap(placed[i][1], placed[j][1])})
        notes = [f"terms={terms!r}: chosen by the caller"]
        if terms != "primary" and not casting:
            notes.append("no point or directional lights: no shadow edges")
        if terms != "primary" and not rgb:
            notes.append("shadow: off, only rgb has shadows (none requested)")
        return TermChoice(terms != "shadow", shadow, notes, intersections=crossing)
    mesh_moves = any(k in moving for k in MESH_POSE)
    geometry_moves = mesh_moves or any(k in moving for k in CAMERA_POSE)
    lights_move = "light_vec" in moving
    if not (geometry_moves or lights_move):
        return TermChoice(False, False, ["no pose or light position/direction is differentiated: boundaries do not move"])
    concave = [i for i, m in enumerate(meshes) if not (m.bvh.is_convex or m.bvh.is_planar)]
    reasons = []

    def hiders(view):
        """Meshes that can hide another (or themselves) seen from the viewpoint, and the pairs (front, back)."""
        pairs = sorted({(i, j) for placed in placements for i in range(M) for j in range(M)
                        if i != j and can_hide(view, placed[i], placed[j])})
        return [i in concave or any(p[0] == i for p in pairs) for i in range(M)], pairs

    primary, primary_meshes, crossing = False, [False] * M, []
    if geometry_moves:
        for c in cameras:
            flags, pairs = hiders(Viewpoint(point=c))
            primary_meshes = [a or b for a, b in zip(primary_meshes, flags)]
            reasons += [f"primary: mesh {i} can hide mesh {j} in the view" for i, j in pairs
                        if f"primary: mesh {i} can hide mesh {j} in the view" not in reasons]
        reasons = [f"primary: mesh {i} is not convex, it can hide parts of itself" for i in concave] + reasons
        primary = any(primary_meshes)
        if mesh_moves:  # a curve where two meshes meet moves with neither; the camera alone moves it like both
            crossing = sorted({(i, j) for placed in placements for i in range(M) for j in range(i + 1, M)
                               if boxes_overlap(placed[i][1], placed[j][1])})
            reasons += [f"primary: meshes {i} and {j} may pass through each other (their boxes overlap): "
                        "their intersection curve is sampled" for i, j in crossing]
        if not (primary or crossing):
            reasons.append("primary: off, only the constant background lies behind every silhouette "
                           "(the interior term is exact there)")
    else:
        reasons.append("primary: off, no mesh or camera pose is differentiated")

    shadow, shadow_meshes = False, None
    if not rgb:
        reasons.append("shadow: off, only rgb has shadows (no rgb output)")
    elif not casting:
        reasons.append("shadow: off, no point or directional lights")
    elif not (mesh_moves or lights_move):
        reasons.append("shadow: off, only the camera moves (shadows stay on their receivers)")
    else:
        shadow_meshes = [False] * M
        for li, kind, vec in casting:
            view = Viewpoint(point=vec) if kind == 0 else Viewpoint(direction=vec)
            casters, pairs = hiders(view)
            shadow_meshes = [a or b for a, b in zip(shadow_meshes, casters)]
            for r in [f"shadow: light {li}, mesh {i} is not convex, it can shadow itself" for i in concave] + \
                    [f"shadow: light {li}, mesh {i} can shadow mesh {j}" for i, j in pairs]:
                if r not in reasons:
                    reasons.append(r)
        shadow = any(shadow_meshes)
        if not shadow:
            reasons.append("shadow: off, no mesh can cast a shadow on another or on itself")
    return TermChoice(primary or bool(crossing), shadow, reasons, primary_meshes,
                      shadow_meshes if shadow else None, crossing)


def choose_for_call(call) -> TermChoice:
    """choose() for a kernel call (torchigd._op._Call): its meshes, lights, views and differentiated inputs."""
    from ._op import TENSORS

    v = call.values
    c = call.config
    moving = {k for k, need in zip(TENSORS, call.needs or []) if need}
    light_vec = v["light_vec"].numpy()  # numpy views: indexing them is cheaper than indexing tensors
    lights = [(l, kind, light_vec[b, l]) for b in range(call.batch) for l, kind in enumerate(c.light_kinds)]
    cameras = v["cam_t"].reshape(-1, 3).numpy()
    R, t = v["R"].numpy(), v["t"].numpy()
    return choose(c.terms, call.meshes, lights, cameras, R, t, moving, rgb="rgb" in c.outputs)
