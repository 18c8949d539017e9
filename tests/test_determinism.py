"""Same seed, same bits: across calls, thread counts and interleaved renders."""
import numpy as np
import pytest
import torch

import torchigd

from conftest import bunny_view


def _render_and_grad(mesh, cam, lights, threads, seed=3, spp=4):
    t = torch.tensor([0.01, -0.02, 0.0], dtype=torch.float64, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=spp, seed=seed, threads=threads)
    (img * img).sum().backward()
    return img.detach().numpy().copy(), t.grad.numpy().copy()


@pytest.mark.parametrize("spp", [4, 16])  # packets of 16 pixels in 4-row bands; a pixel's samples, 1-row bands
def test_bitwise_across_threads_and_calls(bunny, spp):
    cam, lights = bunny_view(bunny, 48)
    ref_img, ref_grad = _render_and_grad(bunny, cam, lights, threads=1, spp=spp)
    for threads in (1, 2, 3, 7):
        img, grad = _render_and_grad(bunny, cam, lights, threads, spp=spp)
        assert np.array_equal(img, ref_img), threads
        assert np.array_equal(grad, ref_grad), threads
    # another render in between changes nothing
    _render_and_grad(bunny, cam, lights, threads=2, seed=99, spp=spp)
    img, grad = _render_and_grad(bunny, cam, lights, threads=2, spp=spp)
    assert np.array_equal(img, ref_img) and np.array_equal(grad, ref_grad)


@pytest.mark.parametrize("sampler", ["lattice", "mirrored"])
def test_seed_changes_noise(bunny, sampler):
    # 2 spp: the mirrored sampler's antithetic pair makes a noisier image than the lattice's two
    # points (about 20 % against 19 % here; its gradients are the less noisy, results_sampler.md)
    cam, lights = bunny_view(bunny, 32)
    a = torchigd.render(bunny, cam, {}, lights=lights, spp=2, seed=0, sampler=sampler)
    b = torchigd.render(bunny, cam, {}, lights=lights, spp=2, seed=1, sampler=sampler)
    assert not torch.equal(a, b)
    assert (a - b).abs().mean() < 0.25 * a.abs().mean()


def test_forward_mode_deterministic(sphere):
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=32, height=32)
    lights = [torchigd.PointLight((2, 3, 4), 30.0)]
    p = {"translation": torch.zeros(3, dtype=torch.float64)}
    g1 = torchigd.gradient_image(sphere, cam, p, direction=torch.tensor([1.0, 0, 0], dtype=torch.float64),
                                 lights=lights, spp=4, threads=1)
    g2 = torchigd.gradient_image(sphere, cam, p, direction=torch.tensor([1.0, 0, 0], dtype=torch.float64),
                                 lights=lights, spp=4, threads=2)
    assert torch.equal(g1, g2)
