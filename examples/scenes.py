"""Scenes where the interior term alone is not the whole derivative
(METHOD.md section 4): something lies behind a moving silhouette, or a
moving shadow falls on a visible surface. The tests, the benchmarks and the
pose demo's --wall variant use them.

Every scene is in units of the bunny's size (the bundled bunny centred and
scaled to a bounding-box diagonal of 1) and names the parameter that moves.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import trimesh

import torchigd

HERE = os.path.dirname(os.path.abspath(__file__))
F64 = torch.float64


@dataclass
class Scene:
    name: str
    meshes: list
    cam: torchigd.Camera
    lights: list
    key: str                 # the params key that moves
    direction: torch.Tensor  # its tangent (same shape as params[key])
    step: float              # finite-difference step along direction: about half a pixel of motion

    def params(self, delta=0.0) -> dict:
        """params with ``key`` at ``delta * direction``."""
        return {self.key: delta * self.direction.clone()}


def unit_bunny(albedo=(0.8, 0.75, 0.7)) -> torchigd.Mesh:
    """The bundled bunny, centred at the origin, bounding-box diagonal 1 (y up)."""
    raw = torchigd.Mesh.load(os.path.join(HERE, "data", "bunny.obj"))
    lo, hi = raw.bounds()
    v = (raw.vertices - (lo + hi) / 2) / float(np.linalg.norm(hi - lo))
    return torchigd.Mesh(v, raw.faces, albedo=albedo)


def sphere(radius, centre=(0, 0, 0), albedo=(0.7, 0.7, 0.8), subdivisions=4) -> torchigd.Mesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return torchigd.Mesh(s.vertices + np.asarray(centre, float), s.faces, albedo=albedo)


def quad(centre, u, v, albedo=(0.6, 0.6, 0.6)) -> torchigd.Mesh:
    """The rectangle centre +- u +- v (two triangles)."""
    c, u, v = (np.asarray(x, float) for x in (centre, u, v))
    return torchigd.Mesh(np.stack([c - u - v, c + u - v, c + u + v, c - u + v]), np.array([[0, 1, 2], [0, 2, 3]]),
                         albedo=albedo)


def _camera(size, eye=(0.0, 0.1, 2.4), target=(0.0, 0.0, 0.0), fov=30.0):
    return torchigd.Camera.look_at(eye=eye, target=target, fov=fov, width=size, height=size)


def _pixel(cam, distance):
    return distance / cam.fx


def wall(z=-0.45, half=2.0) -> torchigd.Mesh:
    return quad((0, 0, z), (half, 0, 0), (0, half, 0), albedo=(0.55, 0.6, 0.65))


def bunny_wall(size=64) -> Scene:
    """The bunny in front of a lit wall, moving sideways; its shadow falls on the wall."""
    cam = _camera(size)
    light = torchigd.PointLight((0.8, 1.2, 2.0), 6.0)
    d = torch.zeros(2, 3, dtype=F64)
    d[0, 0] = 1.0
    return Scene("bunny before a lit wall (bunny x)", [unit_bunny(), wall()], cam, [light], "translation", d,
                 0.5 * _pixel(cam, 2.4))


def sphere_floor(size=64, axis=1) -> Scene:
    """A sphere resting just above a floor, lit from above: its shadow moves with it."""
    cam = _camera(size, eye=(0.0, 0.9, 2.2), target=(0.0, -0.15, 0.0))
    floor = quad((0, -0.36, 0), (2.0, 0, 0), (0, 0, 2.0), albedo=(0.6, 0.6, 0.55))
    light = torchigd.PointLight((0.4, 1.6, 0.6), 6.0)
    d = torch.zeros(2, 3, dtype=F64)
    d[0, axis] = 1.0
    return Scene(f"sphere above a floor with its shadow (sphere {'xyz'[axis]})", [sphere(0.3), floor], cam, [light],
                 "translation", d, 0.5 * _pixel(cam, 2.4))


def overlapping(size=64) -> Scene:
    """Two meshes overlapping in the view, moving in different directions (black background)."""
    cam = _camera(size)
    a = sphere(0.32, centre=(-0.12, 0.0, 0.25), albedo=(0.8, 0.4, 0.3))
    b = unit_bunny(albedo=(0.4, 0.7, 0.8))
    light = torchigd.PointLight((1.0, 1.5, 2.5), 8.0)
    d = torch.tensor([[1.0, 0.3, 0.0], [-0.5, 1.0, 0.0]], dtype=F64)
    return Scene("two overlapping meshes moving apart (sphere +x, bunny +y)", [a, b], cam, [light], "translation", d,
                 0.5 * _pixel(cam, 2.4))


def bunny_self(size=64, motion="translation") -> Scene:
    """The bunny seen from its side and above, so that its ears, head and body cross one another."""
    cam = _camera(size, eye=(2.0, 0.9, 0.9))
    light = torchigd.PointLight((1.5, 2.0, 1.5), 8.0)
    if motion == "translation":
        d, step = torch.tensor([0.0, 0.0, 1.0], dtype=F64), 0.5 * _pixel(cam, 2.4)
    else:
        d, step = torch.tensor([0.0, 1.0, 0.0], dtype=F64), 0.5 * _pixel(cam, 2.4) / 0.3  # 0.3: radius of the ears
    return Scene(f"bunny self-occlusion ({motion})", [unit_bunny()], cam, [light], motion, d, step)


def camera_wall(size=64) -> Scene:
    """The camera translating sideways in front of the bunny and a wall (parallax)."""
    cam = _camera(size)
    light = torchigd.PointLight((0.8, 1.2, 2.0), 6.0)
    return Scene("camera translating in front of a wall (camera x)", [unit_bunny(), wall()], cam, [light],
                 "camera_translation", torch.tensor([1.0, 0.0, 0.0], dtype=F64), 0.5 * _pixel(cam, 2.4))


ACCEPTANCE = {
    "bunny_wall": bunny_wall,
    "sphere_floor": sphere_floor,
    "overlapping": overlapping,
    "bunny_self_translation": lambda size=64: bunny_self(size, "translation"),
    "bunny_self_rotation": lambda size=64: bunny_self(size, "rotation"),
    "camera_wall": camera_wall,
}


# ---- scenes that break encoding- or scale-dependent boundary terms (issue 16) ----

def far_bunny(size=64, offset=(10.0, 0.0, 0.0), scale=1.0) -> Scene:
    """bunny_self's rotation scene, scaled and moved far from the origin: the same picture in world coordinates."""
    off, k = np.asarray(offset, float), float(scale)
    b = unit_bunny()
    mesh = torchigd.Mesh(b.vertices * k + off, b.faces, albedo=b.albedo)
    cam = _camera(size, eye=np.array([2.0, 0.9, 0.9]) * k + off, target=off)
    light = torchigd.PointLight(np.array([1.5, 2.0, 1.5]) * k + off, 8.0 * k * k)
    return Scene(f"bunny rotating, scale {k:g}, {np.linalg.norm(off):g} from the origin", [mesh], cam, [light],
                 "rotation", torch.tensor([0.0, 1.0, 0.0], dtype=F64), 0.5 * _pixel(cam, 2.4 * k) / (0.3 * k))


def mixed_winding(size=64) -> Scene:
    """sphere_floor with 30% of the sphere's faces flipped (scans and ShapeNet files do this): the same picture."""
    sc = sphere_floor(size)
    s = sc.meshes[0]
    faces = s.faces.copy()
    flip = np.random.default_rng(0).random(len(faces)) < 0.3
    faces[flip] = faces[flip][:, ::-1]
    sc.meshes[0] = torchigd.Mesh(s.vertices, faces, albedo=s.albedo)
    sc.name = "sphere with mixed winding above a floor (sphere y)"
    return sc


def two_sheet_card(size=64) -> Scene:
    """A double-sided card made of two copies with their own vertices, before a lit wall, moving sideways."""
    q = quad((0, 0, 0), (0.3, 0, 0), (0, 0.3, 0))
    card = torchigd.Mesh(np.concatenate([q.vertices, q.vertices]), np.concatenate([q.faces, q.faces[:, ::-1] + 4]))
    cam = _camera(size)
    d = torch.zeros(2, 3, dtype=F64)
    d[0, 0] = 1.0
    return Scene("two-sheet card before a lit wall (card x)", [card, wall()], cam,
                 [torchigd.PointLight((0.8, 1.2, 2.0), 6.0)], "translation", d, 0.5 * _pixel(cam, 2.4))


def sunk_sphere(size=64) -> Scene:
    """A sphere pushed 0.14 into the floor, lit from near the camera, moving up: the curve where they meet moves."""
    sc = sphere_floor(size)
    sc.meshes[0] = sphere(0.3, centre=(0, -0.36 + 0.3 - 0.14, 0))
    sc.lights = [torchigd.PointLight((0.2, 1.0, 2.2), 6.0)]
    sc.name = "sphere sunk into a floor (sphere y)"
    return sc


def distant_light(size=64, factor=300.0) -> Scene:
    """sphere_floor with its light 300 times farther, as bright on the floor."""
    sc = sphere_floor(size)
    sc.lights = [torchigd.PointLight(np.array([0.4, 1.6, 0.6]) * factor, 6.0 * factor**2)]
    sc.name = f"sphere above a floor, light {factor:g}x farther (sphere y)"
    return sc


def telephoto(size=64, factor=100.0) -> Scene:
    """bunny_self's rotation scene seen from 100 times farther with the same framing."""
    sc = bunny_self(size, "rotation")
    sc.cam = _camera(size, eye=np.array([2.0, 0.9, 0.9]) * factor, fov=30.0 / factor)
    sc.name = f"bunny rotating, telephoto camera {factor:g}x farther"
    return sc


# The counter-case: two flat quads meeting in a ridge (facing +z), lit from one side. The crease is a
# brightness jump inside the mesh that moves with it, which the interior term carries and Mitsuba 3's
# projective term does not (README, "Beside Mitsuba"). In world units; the camera is 4 away.
RIDGE_VIEW = dict(eye=(0.0, 0.0, 4.0), target=(0.0, 0.0, 0.0), fov=30.0, light=((2.0, 0.5, 3.0), 25.0))


def ridge(size=64) -> Scene:
    v = np.array([[0, -1, 0.5], [0, 1, 0.5], [-1, -1, 0], [-1, 1, 0], [1, -1, 0], [1, 1, 0]], float)
    f = np.array([[0, 3, 2], [0, 1, 3], [0, 5, 1], [0, 4, 5]])
    cam = _camera(size, eye=RIDGE_VIEW["eye"], target=RIDGE_VIEW["target"], fov=RIDGE_VIEW["fov"])
    return Scene("flat ridge (x)", [torchigd.Mesh(v, f, albedo=(0.8, 0.8, 0.8))], cam,
                 [torchigd.PointLight(*RIDGE_VIEW["light"])], "translation", torch.tensor([1.0, 0.0, 0.0], dtype=F64),
                 0.5 * _pixel(cam, RIDGE_VIEW["eye"][2]))


def crossing_cards(size=64, one_mesh=True) -> Scene:
    """Two cards crossing along the vertical line through the origin (30 degrees either side of facing
    the camera), a red one and a blue one, under ambient light: the image is red on one side of the
    line and blue on the other. `one_mesh`: the two cards are one mesh crossing itself, moving in x
    (the line moves with both); else two meshes, the red one alone moving in x (the line slides
    along the blue one at half the red one's speed)."""
    t = np.radians(30.0)
    red = quad((0, 0, 0), (0.4 * np.cos(t), 0, 0.4 * np.sin(t)), (0, 0.35, 0))
    blue = quad((0, 0, 0), (0.4 * np.cos(t), 0, -0.4 * np.sin(t)), (0, 0.35, 0))
    colours = np.array([[0.8, 0.3, 0.2]] * 2 + [[0.2, 0.4, 0.8]] * 2)
    lights = [torchigd.AmbientLight(1.0)]
    cam = _camera(size)
    if one_mesh:
        mesh = torchigd.Mesh(np.concatenate([red.vertices, blue.vertices]), np.concatenate([red.faces, blue.faces + 4]),
                             face_colors=colours)
        return Scene("one mesh crossing itself (x)", [mesh], cam, lights, "translation",
                     torch.tensor([1.0, 0.0, 0.0], dtype=F64), 0.5 * _pixel(cam, 2.4))
    cards = [torchigd.Mesh(red.vertices, red.faces, face_colors=colours[:2]),
             torchigd.Mesh(blue.vertices, blue.faces, face_colors=colours[2:])]
    d = torch.zeros(2, 3, dtype=F64)
    d[0, 0] = 1.0
    return Scene("two crossing meshes, the red one moving (red x)", cards, cam, lights, "translation", d,
                 0.5 * _pixel(cam, 2.4))


def unwelded(mesh: torchigd.Mesh, normals=None) -> torchigd.Mesh:
    """The same surface with every face on its own three vertices (how STL and flat-shaded glTF store it);
    `normals`: (F, 3, 3) per corner, to keep it smooth-shaded (a seam at every edge, as UV-mapped files store them)."""
    return torchigd.Mesh(mesh.vertices[mesh.faces].reshape(-1, 3), np.arange(3 * len(mesh.faces)).reshape(-1, 3),
                         albedo=mesh.albedo, pivot=mesh.pivot, normals=normals)


ROBUSTNESS = {
    "far_bunny": far_bunny,
    "far_bunny_1e3": lambda size=64: far_bunny(size, offset=(1e4, 0, 0), scale=1e3),
    "far_bunny_1e-3": lambda size=64: far_bunny(size, offset=(0.01, 0, 0), scale=1e-3),
    "mixed_winding": mixed_winding,
    "two_sheet_card": two_sheet_card,
    "sunk_sphere": sunk_sphere,
    "distant_light": distant_light,
    "telephoto": telephoto,
}
