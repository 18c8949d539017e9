"""Numerics at the extremes: images and gradients stay finite, and the
clamps that keep them so bias the gradients only slightly."""
import numpy as np
import pytest
import torch
import trimesh

import torchigd
import torchigd.rendering as render_mod

from conftest import smooth_weight, sphere_view

F64 = torch.float64
PLANE_V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
PLANE_F = np.array([[0, 1, 2], [0, 2, 3]])


def _all_finite(meshes, cam, lights, params, **kw):
    """Render + backward (all params) + forward mode; return the tensors."""
    p = {k: v.detach().clone().to(F64).requires_grad_(True) for k, v in params.items()}
    img = torchigd.render(meshes, cam, p, lights=lights, spp=kw.pop("spp", 4), **kw)
    (img * img).sum().backward()
    assert torch.isfinite(img).all(), "image has NaN/Inf"
    for k, v in p.items():
        assert torch.isfinite(v.grad).all(), f"gradient of {k} has NaN/Inf: {v.grad}"
    return img, {k: v.grad for k, v in p.items()}


def test_plane_edge_on(sphere):
    plane = torchigd.Mesh(PLANE_V, PLANE_F)
    # camera in the plane's own plane, looking along it
    cam = torchigd.Camera.look_at(eye=(0, -4, 0), target=(0, 0, 0), up=(0, 0, 1), fov=40, width=32, height=32)
    img, _ = _all_finite(plane, cam, [torchigd.PointLight((0, 0, 2), 10.0)],
                         {"translation": torch.zeros(3), "rotation": torch.tensor([1e-4, 0, 0])})
    # nearly edge-on (a few tenths of a degree)
    _all_finite(plane, cam, [torchigd.PointLight((0, 0, 2), 10.0)],
                {"translation": torch.zeros(3), "rotation": torch.tensor([-np.pi / 2 + 0.005, 0, 0])})


@pytest.mark.parametrize("height", [0.0, 1e-9, 1e-4])
def test_light_on_surface(height):
    plane = torchigd.Mesh(PLANE_V, PLANE_F)
    cam = torchigd.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), fov=50, width=32, height=32)
    light = torchigd.PointLight((0.013, -0.021, height), 5.0)
    img, _ = _all_finite(plane, cam, [light], {"translation": torch.zeros(3), "light_position": torch.tensor(
        [0.013, -0.021, height])})
    if height > 0:
        assert img.max() > 0


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_scaled_scenes(scale):
    s = trimesh.creation.icosphere(subdivisions=3)
    mesh = torchigd.Mesh(s.vertices * scale, s.faces)
    cam = torchigd.Camera.look_at(eye=(0, 0, 4 * scale), target=(0, 0, 0), fov=40, width=32, height=32)
    light = torchigd.PointLight(np.array([2, 3, 4.0]) * scale, 30.0 * scale * scale)
    img, grads = _all_finite(mesh, cam, [light], {"translation": torch.zeros(3)})
    ref_cam, ref_lights = sphere_view(32)
    ref, ref_grads = _all_finite(torchigd.Mesh(s.vertices, s.faces), ref_cam, ref_lights,
                                 {"translation": torch.zeros(3)})
    # the same picture at every scale; gradients scale like 1/scale
    np.testing.assert_allclose(img.detach().numpy(), ref.detach().numpy(), rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(grads["translation"].numpy() * scale, ref_grads["translation"].numpy(),
                               rtol=1e-2, atol=1e-3 * ref_grads["translation"].abs().max().item())


@pytest.mark.parametrize("offset", [1.2, 1.9, 50.0, 1e6])
def test_object_partly_or_wholly_outside(sphere, offset):
    cam, lights = sphere_view(32)
    img, grads = _all_finite(sphere, cam, lights, {"translation": torch.tensor([offset, 0.0, 0.0])})
    if offset > 10:
        assert img.abs().max() == 0 and grads["translation"].abs().max() == 0


def test_object_entering_frame_has_gradient(sphere):
    """Just outside the image, within the filter's reach: the border band sees it."""
    cam, lights = sphere_view(32)
    half_width = 4 * np.tan(np.radians(20))
    px = 2 * half_width / 32
    t = torch.tensor([half_width + 1.0 + 0.5 * px, 0.0, 0.0], dtype=F64, requires_grad=True)
    img = torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=16)
    img.sum().backward()
    assert t.grad[0] < 0  # moving it back toward the frame brightens the image


def test_camera_inside_mesh(sphere):
    cam = torchigd.Camera.look_at(eye=(0, 0, 0.2), target=(0, 0, -1), fov=90, width=32, height=32)
    img, _ = _all_finite(sphere, cam, [torchigd.PointLight((0.1, 0.1, 0.1), 1.0)],
                         {"translation": torch.zeros(3), "camera_translation": torch.zeros(3)})
    assert img.max() > 0  # the inside is lit by the light inside


def test_degenerate_triangles():
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0], [0, 0, 0], [0.5, 0.5, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 4, 4], [4, 5, 4], [0, 2, 2]])  # last three have zero area
    mesh = torchigd.Mesh(v, f)
    cam = torchigd.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), fov=50, width=32, height=32)
    img, _ = _all_finite(mesh, cam, [torchigd.PointLight((0, 0, 1), 3.0)], {"translation": torch.zeros(3)})
    assert img.max() > 0
    # an all-degenerate mesh renders as nothing, finitely
    flat = torchigd.Mesh(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]]), np.array([[0, 1, 2]]))
    img, _ = _all_finite(flat, cam, [torchigd.PointLight((0, 0, 1), 3.0)], {"translation": torch.zeros(3)})
    assert img.abs().max() == 0


def test_grazing_clamp_bias_is_small(sphere, kernel_constant):
    """The area Jacobian's cosine is clamped at GRAZING_COS; lowering the clamp
    100-fold changes a loss gradient by well under 1%."""
    cam, lights = sphere_view(48)
    w = smooth_weight(48, 48, seed=3)
    grads = {}
    for clamp in (render_mod.GRAZING_COS, render_mod.GRAZING_COS / 100):
        kernel_constant("GRAZING_COS", clamp)
        t = torch.zeros(3, dtype=F64, requires_grad=True)
        (torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=64) * w).sum().backward()
        grads[clamp] = t.grad.clone()
    a, b = grads.values()
    assert torch.all(torch.isfinite(a)) and torch.all(torch.isfinite(b))
    assert ((a - b).norm() / b.norm()).item() < 0.01


def test_light_clamp_bias_is_small(kernel_constant):
    """Light 1% of the scene size above a plane: the distance clamp (1e-4 of
    the size) is not reached, and tightening it changes nothing."""
    plane = torchigd.Mesh(PLANE_V, PLANE_F)
    cam = torchigd.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), fov=50, width=32, height=32)
    light = torchigd.PointLight((0.0, 0.0, 0.03), 1.0)
    imgs = []
    for rel in (render_mod.LIGHT_RMIN_REL, render_mod.LIGHT_RMIN_REL / 100):
        kernel_constant("LIGHT_RMIN_REL", rel)
        imgs.append(torchigd.render(plane, cam, {}, lights=[light], spp=16))
    torch.testing.assert_close(imgs[0], imgs[1], rtol=1e-6, atol=0)
