"""The backward (and jvp) are the exact derivatives of the estimator R(t; t0):
torch.autograd.gradcheck in float64 on shade(trace(...), .), default tolerances."""
import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

import torchigd

from conftest import bunny_view, sphere_view

F64 = torch.float64


def _check(samples, params: dict):
    keys = list(params)
    values = tuple(v.detach().clone().to(F64).requires_grad_(True) for v in params.values())

    def f(*vals):
        return torchigd.shade(samples, dict(zip(keys, vals)))

    assert f(*values).abs().sum() > 0, "the check needs a non-empty image"
    assert gradcheck(f, values, check_forward_ad=True)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_sphere_translation(sphere, axis):
    cam, lights = sphere_view(16)
    t = torch.zeros(3, dtype=F64)
    t[axis] = 0.05
    samples = torchigd.trace(sphere, cam, {"translation": t}, lights=lights, spp=2, seed=axis)
    _check(samples, {"translation": t})


def test_bunny_translation(bunny):
    cam, lights = bunny_view(bunny, 16)
    t = torch.tensor([0.003, -0.002, 0.004], dtype=F64)
    samples = torchigd.trace(bunny, cam, {"translation": t}, lights=lights, spp=2)
    _check(samples, {"translation": t})


@pytest.mark.parametrize("filt", ["gaussian", "tent", "box"])
@pytest.mark.parametrize("spp", [16, 20])
def test_a_pixels_samples_gathered_together(bunny, filt, spp):
    """At spp >= 16 a pixel's samples come in a row and their gathers are done together
    (GradientRun: 16 lanes; at 20 spp a run of 16, then one of 4 in four lanes)."""
    cam, lights = bunny_view(bunny, 8)
    t = torch.tensor([0.003, -0.002, 0.004], dtype=F64)
    w = torch.tensor([0.01, 0.02, -0.01], dtype=F64)
    samples = torchigd.trace(bunny, cam, {"translation": t, "rotation": w}, lights=lights, spp=spp, filter=filt)
    _check(samples, {"translation": t, "rotation": w})


def test_a_pixels_samples_gathered_together_in_five_channels(bunny):
    cam, lights = bunny_view(bunny, 8)
    t = torch.tensor([0.003, -0.002, 0.004], dtype=F64, requires_grad=True)
    outputs = ("rgb", "mask", "depth")
    samples = torchigd.trace(bunny, cam, {"translation": t.detach()}, lights=lights, spp=16, outputs=outputs)

    def f(x):
        out = torchigd.shade(samples, {"translation": x}, outputs=outputs)
        return torch.cat([out[k].reshape(8, 8, -1) for k in outputs], -1)

    assert gradcheck(f, (t,), check_forward_ad=True)


def test_two_meshes_move_separately(sphere):
    cam, lights = sphere_view(16)
    t = torch.tensor([[-0.8, 0.1, 0.0], [0.9, -0.2, -0.5]], dtype=F64)
    samples = torchigd.trace([sphere, sphere], cam, {"translation": t}, lights=lights, spp=2)
    assert set(np.unique(samples.hit_mesh)) == {0, 1}
    _check(samples, {"translation": t})


def test_tent_filter_and_background(sphere):
    cam, lights = sphere_view(12)
    t = torch.tensor([0.02, 0.01, -0.03], dtype=F64)
    samples = torchigd.trace(sphere, cam, {"translation": t}, lights=lights, spp=2, filter="tent", background=0.2)
    _check(samples, {"translation": t})


def test_shade_at_traced_pose_equals_render(bunny):
    cam, lights = bunny_view(bunny, 32)
    p = {"translation": torch.tensor([0.001, 0.0, 0.0], dtype=F64)}
    img = torchigd.render(bunny, cam, p, lights=lights, spp=3, seed=5)
    shaded = torchigd.shade(torchigd.trace(bunny, cam, p, lights=lights, spp=3, seed=5), p)
    torch.testing.assert_close(shaded, img, rtol=1e-12, atol=1e-12)


def test_render_backward_matches_shade_backward(sphere):
    cam, lights = sphere_view(24)
    w = torch.rand(24, 24, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    grads = []
    for fn in ("render", "shade"):
        t = torch.tensor([0.1, 0.0, 0.0], dtype=F64, requires_grad=True)
        if fn == "render":
            img = torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=2)
        else:
            s = torchigd.trace(sphere, cam, {"translation": t.detach()}, lights=lights, spp=2)
            img = torchigd.shade(s, {"translation": t})
        (img * w).sum().backward()
        grads.append(t.grad)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-10, atol=1e-12)


def test_jvp_matches_vjp(sphere):
    cam, lights = sphere_view(24)
    w = torch.rand(24, 24, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    t = torch.zeros(3, dtype=F64, requires_grad=True)
    (torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=2) * w).sum().backward()
    for axis in range(3):
        d = torch.zeros(3, dtype=F64)
        d[axis] = 1
        gi = torchigd.gradient_image(sphere, cam, {"translation": torch.zeros(3, dtype=F64)}, direction=d,
                                     lights=lights, spp=2)
        assert gi.shape == (24, 24, 3)
        torch.testing.assert_close((gi * w).sum(), t.grad[axis], rtol=1e-10, atol=1e-12)


def test_box_filter_warns_once(sphere):
    import torchigd.rendering as r

    cam, lights = sphere_view(8)
    r._box_warned = False
    t = torch.zeros(3, requires_grad=True)
    with pytest.warns(UserWarning, match="box"):
        torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=1, filter="box").sum().backward()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t.grad = None
        torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=1, filter="box").sum().backward()


def test_missed_and_other_mesh_samples_do_not_depend_on_translation(sphere):
    cam, lights = sphere_view(16)
    t = torch.tensor([[-0.9, 0.0, 0.0], [0.9, 0.0, 0.0]], dtype=F64, requires_grad=True)
    img = torchigd.render([sphere, sphere], cam, {"translation": t}, lights=lights, spp=2)
    # a loss on the left half only: the right sphere's translation gets no gradient
    img[:, :5].sum().backward()
    assert t.grad[0].abs().sum() > 0
    assert torch.all(t.grad[1] == 0)
