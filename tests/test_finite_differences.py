"""The interior gradients against finite differences of independent renders
(the true image derivative), on black backgrounds where the interior term is
the whole derivative (METHOD.md section 4)."""
import os
import sys

import numpy as np
import pytest
import torch

import torchigd

from conftest import bunny_view, smooth_weight, sphere_view

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
import scenes  # noqa: E402
from torchigd.finite_differences import F64, agree, box3, image_fd, pixel_world_size, rel_l1, scalar_fd, scalar_grad

AXES = {"x (across)": [1.0, 0, 0], "y (across)": [0, 1.0, 0], "z (toward camera)": [0, 0, 1.0]}


def _step(cam, axis_name, distance, size):
    """About half a pixel of image motion: across the view directly, toward the camera via the silhouette."""
    px = pixel_world_size(cam, distance)
    if axis_name.startswith("z"):
        return 0.5 * px * distance / (size / 2)  # silhouette radius `size/2` grows by d/z per unit
    return 0.5 * px


@pytest.mark.parametrize("axis", list(AXES))
def test_sphere_scalar_loss(sphere, axis):
    cam, lights = sphere_view(48)
    w = smooth_weight(48, 48, seed=1)
    d = torch.tensor(AXES[axis], dtype=F64)
    grads = scalar_grad(sphere, cam, lights, "translation", d, w, spp=32, seeds=range(4))
    fds = scalar_fd(sphere, cam, lights, "translation", d, _step(cam, axis, 4.0, 2.0), w, spp=128, seeds=range(100, 103))
    ok, diff, se = agree(grads, fds)
    print(f"sphere {axis}: interior {grads.mean():.4f} +- {grads.std() / 2:.4f}, FD {fds.mean():.4f}")
    assert ok, (grads, fds, diff, se)


@pytest.mark.parametrize("axis", list(AXES))
def test_bunny_scalar_loss(bunny, axis):
    cam, lights = bunny_view(bunny, 48)
    lo, hi = bunny.bounds()
    size = float(np.linalg.norm(hi - lo))
    w = smooth_weight(48, 48, seed=2)
    d = torch.tensor(AXES[axis], dtype=F64)
    grads = scalar_grad(bunny, cam, lights, "translation", d, w, spp=32, seeds=range(4))
    fds = scalar_fd(bunny, cam, lights, "translation", d, _step(cam, axis, 2.2 * size, size), w, spp=128,
                    seeds=range(100, 103))
    ok, diff, se = agree(grads, fds)
    print(f"bunny {axis}: interior {grads.mean():.4f} +- {grads.std() / 2:.4f}, FD {fds.mean():.4f}")
    assert ok, (grads, fds, diff, se)


@pytest.mark.parametrize("axis", ["x (across)", "z (toward camera)"])
def test_sphere_gradient_image(sphere, axis):
    size = 48
    cam, lights = sphere_view(size)
    d = torch.tensor(AXES[axis], dtype=F64)
    g = torchigd.gradient_image(sphere, cam, {"translation": torch.zeros(3, dtype=F64)}, direction=d, lights=lights,
                                spp=256).numpy()
    fd = image_fd(sphere, cam, lights, "translation", d, _step(cam, axis, 4.0, 2.0), spp=1024, seeds=range(2))
    err = rel_l1(box3(g), box3(fd))
    print(f"sphere gradient image {axis}: relative L1 {err:.3f} (3x3 smoothed), {rel_l1(g, fd):.3f} raw")
    assert err < 0.15


def test_bunny_gradient_image_figure(bunny):
    """Printed, not asserted tightly: the bunny's self-occlusion is a boundary
    the interior term does not see (issue: boundary corrections)."""
    cam, lights = bunny_view(bunny, 48)
    lo, hi = bunny.bounds()
    size = float(np.linalg.norm(hi - lo))
    d = torch.tensor([0, 1.0, 0], dtype=F64)
    g = torchigd.gradient_image(bunny, cam, {"translation": torch.zeros(3, dtype=F64)}, direction=d, lights=lights,
                                spp=256).numpy()
    fd = image_fd(bunny, cam, lights, "translation", d, _step(cam, "y", 2.2 * size, size), spp=1024, seeds=range(2))
    err = rel_l1(box3(g), box3(fd))
    print(f"bunny gradient image (moving up): relative L1 {err:.3f} after 3x3 smoothing")
    assert np.isfinite(err) and err < 0.5


def test_a_mesh_crossing_itself_needs_no_curve_term():
    """One mesh made of two crossing cards, red and blue: the line where they cross is a colour jump
    that moves with both of its surfaces, so the interior term carries it (like a crease) and
    terms="auto" samples no curve for one mesh. The same cards as two meshes, the red one alone
    moving, are the contrast: there the line slides along the blue card at half the red one's
    speed, the interior term alone is far off and the intersection term is needed."""
    size = 48
    columns = (np.arange(size) - (size - 1) / 2)[None, :, None]
    w = smooth_weight(size, size, seed=3) * torch.tensor(np.exp(-(columns / 5.0) ** 2) * np.ones((size, 1, 3)))
    one = scenes.crossing_cards(size, one_mesh=True)
    row = torchigd.render(one.meshes, one.cam, {}, lights=one.lights, spp=16).numpy()[size // 2]
    assert row[size // 2 + 3, 0] > 2 * row[size // 2 + 3, 2] and row[size // 2 - 4, 2] > 2 * row[size // 2 - 4, 0]
    moving = {one.key: one.direction.clone().requires_grad_(True)}
    e = torchigd.explain(one.meshes, one.cam, moving, lights=one.lights)
    assert e.edges["intersection_segments"] == 0, e
    fd = scalar_fd(one.meshes, one.cam, one.lights, one.key, one.direction, one.step, w, spp=128, seeds=range(100, 103))
    for terms in ("interior", "auto"):
        g = scalar_grad(one.meshes, one.cam, one.lights, one.key, one.direction, w, spp=32, seeds=range(4), terms=terms)
        ok, diff, se = agree(g, fd)
        print(f"one mesh crossing itself, {terms}: {g.mean():.2f} +- {g.std() / 2:.2f}, FD {fd.mean():.2f}")
        assert ok, (terms, g, fd, diff, se)
    two = scenes.crossing_cards(size, one_mesh=False)
    fd = scalar_fd(two.meshes, two.cam, two.lights, two.key, two.direction, two.step, w, spp=128, seeds=range(100, 103))
    g = {terms: scalar_grad(two.meshes, two.cam, two.lights, two.key, two.direction, w, spp=32, seeds=range(4),
                            terms=terms) for terms in ("interior", "auto")}
    print(f"two meshes, red moving: interior {g['interior'].mean():.2f}, auto {g['auto'].mean():.2f}, FD {fd.mean():.2f}")
    assert not agree(g["interior"], fd)[0] and abs(g["interior"].mean() - fd.mean()) > 0.5 * abs(fd.mean())
    assert agree(g["auto"], fd)[0], (g["auto"], fd)


def test_flat_ridge_crease_moves_with_the_mesh():
    """Two flat quads meeting in a ridge, lit from one side: the crease is a brightness jump inside the
    mesh (no silhouette, no occlusion) that moves with it. The interior term carries it (the filter
    moves with the samples on both sides); Mitsuba 3's projective term samples only silhouettes and
    gets such scenes wrong with flat normals (README, "Beside Mitsuba")."""
    size = 48
    sc = scenes.ridge(size)
    (ridge,), cam, lights = sc.meshes, sc.cam, sc.lights
    img = torchigd.render(ridge, cam, {}, lights=lights, spp=16).numpy()
    row = img[size // 2, :, 0]
    assert row[size // 2 + 4] > 1.5 * row[size // 2 - 4] > 0  # the lit face is brighter: a crease jump
    # a weight that changes across the crease, so that its motion matters to the loss
    xx = np.linspace(-1, 1, size)[None, :, None] * np.ones((size, 1, 3))
    w = torch.tensor(np.exp(-4 * xx ** 2))
    for d in ([1.0, 0, 0], [0.0, 0.0, 1.0]):
        d = torch.tensor(d, dtype=F64)
        grads = scalar_grad(ridge, cam, lights, "translation", d, w, spp=32, seeds=range(4))
        fds = scalar_fd(ridge, cam, lights, "translation", d, sc.step, w, spp=128,
                        seeds=range(100, 103))
        ok, diff, se = agree(grads, fds)
        print(f"ridge {d.tolist()}: {grads.mean():.4f} +- {grads.std() / 2:.4f}, FD {fds.mean():.4f}")
        assert ok, (grads, fds, diff, se)
