"""Forward radiance against closed forms (METHOD.md sections 1-2)."""
import math

import numpy as np
import pytest
import torch

import torchigd

ALBEDO = np.array([0.9, 0.6, 0.3])
LIGHT_P = np.array([0.3, -0.2, 1.0])
LIGHT_I = 10.0


def _profile(kind, s):
    """The filters' 1D profiles, written independently of the C++."""
    a = np.abs(s)
    if kind == "box":
        return (a < 0.5).astype(float)
    if kind == "tent":
        return np.clip(1 - a, 0, None)
    tail = math.exp(-8.0)  # sigma 0.5, radius 2
    w = np.where(a < 2, np.exp(-s * s / 0.5) - tail, 0.0)
    norm = 0.5 * math.sqrt(2 * math.pi) * math.erf(2 / (0.5 * math.sqrt(2))) - 4 * tail
    return w / norm


RADIUS = {"box": 0.5, "tent": 1.0, "gaussian": 2.0}


def _plane_scene(size):
    plane = torchigd.Mesh([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], [[0, 1, 2], [0, 2, 3]], albedo=ALBEDO)
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=size, height=size)
    return plane, cam, [torchigd.PointLight(LIGHT_P, LIGHT_I)]


def _closed_form_radiance(cam, u, v):
    x = np.stack([4 * (u - cam.cx) / cam.fx, -4 * (v - cam.cy) / cam.fy, np.zeros_like(u)], -1)
    d = LIGHT_P - x
    r = np.linalg.norm(d, axis=-1)
    g = np.clip(d[..., 2], 0, None) / r**3
    return (ALBEDO / math.pi)[None] * LIGHT_I * g[..., None]


def _reference_image(cam, kind, nodes=12):
    """Pixel j = integral of W_j(u) L(u) du, by Gauss-Legendre per unit cell of the filter support."""
    r = RADIUS[kind]
    cells = max(1, int(math.ceil(2 * r)))
    x, w = np.polynomial.legendre.leggauss(nodes)
    offs = np.concatenate([-r + (k + (x + 1) / 2) * (2 * r / cells) for k in range(cells)])
    wts = np.concatenate([w / 2 * (2 * r / cells)] * cells) * _profile(kind, offs)
    H, W = cam.height, cam.width
    ref = np.zeros((H, W, 3))
    for row in range(H):
        vv = row + 0.5 + offs
        for col in range(W):
            uu = col + 0.5 + offs
            U, V = np.meshgrid(uu, vv)
            L = _closed_form_radiance(cam, U, V)
            ref[row, col] = np.einsum("i,j,ijc->c", wts, wts, L)
    return ref


@pytest.mark.parametrize("kind", ["gaussian", "tent", "box"])
def test_plane_matches_closed_form(kind):
    plane, cam, lights = _plane_scene(24)
    ref = _reference_image(cam, kind)
    renders = np.stack([
        torchigd.render(plane, cam, {}, lights=lights, spp=32, seed=s, filter=kind).double().numpy()
        for s in range(6)
    ])
    mean = renders.mean(0)
    se = renders.std(0, ddof=1) / math.sqrt(len(renders))
    z2 = ((mean - ref) / np.maximum(se, 1e-12 * ref.max())) ** 2
    # unbiased: the squared z-scores average about 1 (not a systematic offset)
    assert 0.3 < z2.mean() < 2.5, z2.mean()
    assert np.max(np.abs(mean - ref) / ref) < 0.06


@pytest.mark.parametrize("kind", ["gaussian", "tent", "box"])
@pytest.mark.parametrize("background", [0.25, (0.1, 0.5, 2.0)])
def test_constant_background_is_exact(kind, background, sphere):
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=17, height=13)
    # the sphere sits behind the camera: every ray misses
    img = torchigd.render(sphere, cam, {"translation": torch.tensor([0.0, 0.0, 10.0])}, spp=3, filter=kind,
                          background=background)
    expected = np.broadcast_to(np.asarray(background, dtype=np.float32), (13, 17, 3))
    assert np.array_equal(img.numpy(), expected)


def test_background_outside_object_is_exact_with_object_in_view(sphere):
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=32, height=32)
    img = torchigd.render(sphere, cam, {}, lights=[torchigd.PointLight((0, 0, 4), 50.0)], spp=4,
                          background=0.3).numpy()
    # corners are more than the filter radius away from the sphere's silhouette
    assert np.all(img[:3, :3] == np.float32(0.3)) and np.all(img[-3:, -3:] == np.float32(0.3))
    assert abs(img[16, 16, 0] - 0.3) > 0.05


def test_filters_normalised_and_derivatives():
    from torchigd import _tracer

    for kind, kid in (("box", 0), ("tent", 1), ("gaussian", 2)):
        s = np.linspace(-2.5, 2.5, 200001)
        w, dw, radius = _tracer.filter_profile(kid, s)
        assert radius == RADIUS[kind]
        assert abs(np.trapezoid(w, s) - 1.0) < 1e-4, kind
        np.testing.assert_allclose(w, _profile(kind, s), atol=1e-12)
        if kind != "box":
            inside = np.abs(s) < radius - 1e-3
            num = np.gradient(w, s)
            kink = np.abs(s) < 1e-3  # the tent's peak
            sel = inside & ~kink
            np.testing.assert_allclose(dw[sel], num[sel], atol=2e-3 * np.abs(dw).max())


def test_shadow_blocks_light():
    plane = torchigd.Mesh([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], [[0, 1, 2], [0, 2, 3]])
    blocker = torchigd.Mesh([[-0.3, -0.3, 1.0], [0.3, -0.3, 1.0], [0.3, 0.3, 1.0], [-0.3, 0.3, 1.0]],
                            [[0, 1, 2], [0, 2, 3]])
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=64, height=64)
    # light right above: the blocker's shadow falls on the plane's centre, seen past the blocker's edge
    light = torchigd.PointLight((0, 0, 2.0), 5.0)
    with_blocker = torchigd.render([plane, blocker], cam, {"translation": torch.tensor([[0, 0, 0], [1.2, 0, 0]])},
                                   lights=[light], spp=8, filter="box").numpy()
    without = torchigd.render(plane, cam, {}, lights=[light], spp=8, filter="box").numpy()
    # the pixel under the light (centre) sees the plane: lit without blocker, dark when the blocker shadows it
    shadowed = torchigd.render([plane, blocker], cam, {"translation": torch.tensor([[0, 0, 0], [0, 0, 0.0]])},
                               lights=[light], spp=8, filter="box").numpy()
    assert without[32, 32, 0] > 0.1
    assert with_blocker[32, 32, 0] == pytest.approx(without[32, 32, 0], rel=1e-5)
    # blocker at the centre: the camera sees the blocker's top, lit (faces the light)
    assert shadowed[32, 32, 0] > 0
    # just outside the blocker's image but inside its shadow footprint on the plane: dark
    shadow_px = cam.project(np.array([[0.5, 0.0, 0.0]]))[0][0]
    col, row = int(shadow_px[0]), int(shadow_px[1])
    assert shadowed[row, col, 0] < 0.05 * without[row, col, 0]


@pytest.mark.parametrize("kind", ["gaussian", "tent", "box"])
@pytest.mark.parametrize("spp", [3, 16, 20])
def test_image_is_the_filtered_sum_of_its_samples(kind, spp, sphere):
    """Each pixel is sum_i W(centre - position_i) value_i / spp over the traced samples: the splat
    (which sums a pixel's samples in a tile before adding them) against one written here with the
    profiles above. spp 3 and 20 split pixels across packets; the sphere leaves the frame, so
    windows are clipped at the image's borders."""
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=23, height=17)
    t = np.array([1.1, 0.3, 0.0])
    params = {"translation": torch.tensor(t)}
    depth = torchigd.render(sphere, cam, params, spp=spp, filter=kind, outputs=("depth",))["depth"]
    samples = torchigd.trace(sphere, cam, params, spp=spp, filter=kind, outputs=("depth",))
    x = samples.hit_points + t  # no rotation: world = rest + translation
    uv, front = cam.project(x)
    assert front.all() and len(x) > 100 * spp
    z = (x - cam.position) @ cam.rotation[:, 2]
    wx = _profile(kind, np.arange(cam.width)[None] + 0.5 - uv[:, :1])
    wy = _profile(kind, np.arange(cam.height)[None] + 0.5 - uv[:, 1:])
    ref = np.einsum("n,nh,nw->hw", z, wy, wx) / spp
    assert kind == "box" or (uv[:, 0] > cam.width).any()  # samples in the band right of the image
    np.testing.assert_allclose(depth.numpy().reshape(ref.shape), ref, rtol=1e-9, atol=1e-12 * ref.max())
