"""render(..., sampler="mirrored") (the default): where its samples lie, that it stays
unbiased (finite differences, gradcheck), deterministic, and that it lowers
the gradient noise it was made for (benchmarks/sampler_noise.py measures it)."""
import numpy as np
import pytest
import torch
import trimesh

import torchigd

from conftest import smooth_weight, sphere_view
from torchigd.finite_differences import F64, agree, box3, image_fd, pixel_world_size, rel_l1, scalar_fd, scalar_grad


def _wall():
    """A square filling the view of a 16x16 camera: every sample hits it."""
    v = np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], float)
    mesh = torchigd.Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))
    cam = torchigd.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), fov=40, width=16, height=16)
    return mesh, cam


@pytest.mark.parametrize("spp", [4, 16])
def test_mirrored_samples_come_in_reflected_groups_of_four(spp):
    mesh, cam = _wall()
    samples = torchigd.trace(mesh, cam, {}, spp=spp, seed=5, sampler="mirrored")
    uv, front = cam.project(np.asarray(samples.hit_points))
    assert front.all()
    pixel = np.floor(uv).astype(int)
    inside = (pixel >= 0).all(1) & (pixel < 16).all(1)
    uv, pixel = uv[inside], pixel[inside]
    key = pixel[:, 1] * 16 + pixel[:, 0]
    checked = 0
    for k in np.unique(key):
        off = uv[key == k] - pixel[key == k]
        assert len(off) == spp
        # the reflections of a point set closed under x -> 1-x and y -> 1-y: sorted, each axis pairs up to 1
        for axis in (0, 1):
            s = np.sort(off[:, axis])
            np.testing.assert_allclose(s + s[::-1], 1.0, atol=1e-4)  # hit points are stored in float32
        # and the pairs (x, y) themselves: the four corners of a rectangle centred on the pixel centre
        for x, y in off:
            for rx, ry in ((1 - x, 1 - y), (1 - x, y), (x, 1 - y)):
                assert np.min(np.abs(off - [rx, ry]).sum(1)) < 2e-4
        checked += 1
    assert checked > 100
    # the lattice sampler is not mirrored (the test above can fail)
    lat = torchigd.trace(mesh, cam, {}, spp=spp, seed=5, sampler="lattice")
    uv, _ = cam.project(np.asarray(lat.hit_points))
    off = uv[:spp] - np.floor(uv[:spp])
    s = np.sort(off[:, 0])
    assert np.abs(s + s[::-1] - 1).max() > 1e-3


def test_unknown_sampler_is_refused(sphere):
    cam, lights = sphere_view(8)
    with pytest.raises(ValueError, match="sampler: expected one of"):
        torchigd.render(sphere, cam, {}, lights=lights, sampler="sobol")


def test_mirrored_is_deterministic_across_threads(sphere):
    cam, lights = sphere_view(24)
    out = []
    for threads in (1, 2, 5):
        t = torch.tensor([0.01, 0.02, 0.0], dtype=F64, requires_grad=True)
        img = torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=8, seed=2, threads=threads,
                              sampler="mirrored")
        (img * img).sum().backward()
        out.append((img.detach().numpy(), t.grad.numpy()))
    for img, grad in out[1:]:
        assert np.array_equal(img, out[0][0]) and np.array_equal(grad, out[0][1])


def test_mirrored_estimator_passes_gradcheck(sphere):
    cam, lights = sphere_view(12)
    samples = torchigd.trace(sphere, cam, {"translation": torch.zeros(3, dtype=F64)}, lights=lights, spp=4,
                             sampler="mirrored")
    w = smooth_weight(12, 12)
    t = torch.tensor([0.01, -0.02, 0.03], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: (torchigd.shade(samples, {"translation": t}) * w).sum(), (t,))
    # at the traced pose it is the render the samples came from (interior term)
    np.testing.assert_allclose(torchigd.shade(samples, {"translation": torch.zeros(3, dtype=F64)}).numpy(),
                               torchigd.render(sphere, cam, {"translation": torch.zeros(3, dtype=F64)}, lights=lights,
                                               spp=4, sampler="mirrored").numpy(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("key,direction", [("translation", [0.0, 1.0, 0.3]), ("rotation", [0.2, 1.0, 0.0]),
                                           ("camera_translation", [1.0, 0.0, 0.0])])
def test_mirrored_gradient_agrees_with_finite_differences(bunny, key, direction):
    """Unbiased: the same derivative as independent (lattice) renders, on a self-occluding mesh with auto terms."""
    from conftest import bunny_view

    cam, lights = bunny_view(bunny, 48)
    lo, hi = bunny.bounds()
    size = float(np.linalg.norm(hi - lo))
    w = smooth_weight(48, 48, seed=4)
    d = torch.tensor(direction, dtype=F64)
    h = 0.5 * pixel_world_size(cam, 2.2 * size) / (size if key == "rotation" else 1.0)
    grads = scalar_grad(bunny, cam, lights, key, d, w, spp=16, seeds=range(4), sampler="mirrored")
    fds = scalar_fd(bunny, cam, lights, key, d, h, w, spp=128, seeds=range(100, 103))
    ok, diff, se = agree(grads, fds)
    print(f"{key}: mirrored {grads.mean():.4f} +- {grads.std() / 2:.4f}, FD {fds.mean():.4f}")
    assert ok, (grads, fds, diff, se)


def test_mirrored_gradient_image_is_less_noisy():
    """The point of the sampler: on a smooth convex object, where the filter-motion noise dominates,
    the 16-spp gradient image is much closer to finite differences than the lattice's (measured 0.12x)."""
    s = trimesh.creation.icosphere(subdivisions=4)
    mesh = torchigd.Mesh(s.vertices * np.array([0.8, 1.0, 0.6]), s.faces)
    size = 48
    cam = torchigd.Camera.look_at(eye=(0, 0, 4.4), target=(0, 0, 0), fov=30, width=size, height=size)
    lights = [torchigd.PointLight((0.0, 0.0, 4.4), 30.0)]
    d = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    zero = {"translation": torch.zeros(3, dtype=F64)}
    fd = image_fd(mesh, cam, lights, "translation", d, 0.5 * pixel_world_size(cam, 4.4), spp=512, seeds=range(2))
    err = {}
    for sampler in ("lattice", "mirrored"):
        g = [torchigd.gradient_image(mesh, cam, zero, direction=d, lights=lights, spp=16, seed=s,
                                     sampler=sampler).numpy() for s in range(2)]
        err[sampler] = np.mean([rel_l1(box3(x), box3(fd)) for x in g])
    print(err)
    assert err["mirrored"] < 0.6 * err["lattice"], err
