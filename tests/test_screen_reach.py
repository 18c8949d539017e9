"""Camera packets out of the scene's reach are not traced (csrc/screen_bounds.h): the projections
of the meshes' face-cluster boxes, widened, bound where a camera sample can hit anything. What
they leave out must be only samples that would have missed, at every scale and placement."""
import os
import sys

import numpy as np
import pytest
import torch

import torchigd

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from common import our_rays_only  # noqa: E402


def _scene(kind):
    """The bunny (scaled and moved per `kind`), a camera and a light."""
    base = torchigd.Mesh.load(os.path.join(os.path.dirname(__file__), "..", "examples", "data", "bunny.obj"))
    lo, hi = base.bounds()
    scale, offset, look_off, distance = 1.0, np.zeros(3), np.zeros(3), 2.2
    if kind == "far":  # a few pixels across: the 2-pixel margin is most of the rectangle
        distance = 40.0
    elif kind == "off_frame":  # the optical axis beside the bunny: it leaves the frame on one side
        look_off = np.array([0.55, 0.3, 0.0])
    elif kind == "huge_coordinates":  # float32 rounding of rays and instances is large in pixels here
        offset = np.array([3e4, -2e4, 1e4])
    elif kind == "tiny":
        scale = 1e-4
    v = (base.vertices - (lo + hi) / 2) * scale + offset
    mesh = torchigd.Mesh(v, base.faces)
    size = float(np.linalg.norm(hi - lo)) * scale
    target = offset + look_off * size
    eye = target + np.array([0.0, 0.0, distance * size])
    cam = torchigd.Camera.look_at(eye=eye, target=target, fov=30, width=48, height=40)
    light = torchigd.PointLight(position=offset + size * np.array([1.0, 2.0, 1.0]), intensity=20 * size * size)
    return mesh, cam, [light], eye, size


def _behind_camera(eye, size):
    """A small triangle behind the camera, below and left of it (away from the light): the scene's
    box then reaches behind the camera, where its projection is unbounded, so every sample is
    traced. No camera ray can hit it, and no shadow ray passes it."""
    c = eye + size * np.array([-2.0, -2.0, 3.0])
    return torchigd.Mesh(c + 0.01 * size * np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), [[0, 1, 2]])


@pytest.mark.parametrize("kind", ["framed", "far", "off_frame", "huge_coordinates", "tiny"])
@pytest.mark.parametrize("spp", [4, 16, 24])  # 4x4-pixel packets; a pixel's own; packets across pixels
def test_untraced_packets_are_only_misses(kind, spp):
    mesh, cam, lights, eye, size = _scene(kind)
    everywhere = [mesh, _behind_camera(eye, size)]
    t = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    outs, grads = [], []
    for meshes in ([mesh], everywhere):
        params = {"translation": t if len(meshes) == 1 else torch.stack([t, torch.zeros(3, dtype=torch.float64)])}
        out = torchigd.render(meshes, cam, params, lights=lights, spp=spp, terms="interior",
                              outputs=("rgb", "mask", "mesh_id", "face_id"))
        (out["rgb"].square().sum() + out["mask"].sum()).backward()
        outs.append(out)
        grads.append(t.grad.clone())
        t.grad = None
    assert float(outs[0]["mask"].sum()) > 0, "the bunny is in view"
    for key in ("rgb", "mask", "mesh_id", "face_id"):
        assert torch.equal(outs[0][key], outs[1][key]), key
    assert torch.equal(grads[0], grads[1])


@pytest.mark.parametrize("kind, most", [("far", 0.05), ("framed", 0.45)])
def test_the_background_is_not_traced(kind, most):
    """Camera rays traced (no lights: no shadow rays) against every sample's. Framed, the bunny's
    pixels with a hit are 0.21 of them and its box's projection 0.51: the cluster boxes bound
    it tighter than one box would."""
    mesh, cam, _, eye, size = _scene(kind)
    traced = our_rays_only(mesh, cam, [], 16)()
    all_samples = our_rays_only([mesh, _behind_camera(eye, size)], cam, [], 16)()
    assert all_samples == (cam.width + 4) * (cam.height + 4) * 16  # the Gaussian's 2-pixel band included
    assert traced < most * all_samples, (traced, all_samples)
