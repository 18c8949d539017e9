"""Rotation, camera, albedo and light parameters; batches."""
import math

import numpy as np
import pytest
import torch
import trimesh
from torch.autograd import gradcheck

import torchigd
from torchigd.finite_differences import agree, scalar_fd, scalar_grad

from conftest import smooth_weight

F64 = torch.float64


@pytest.fixture(scope="module")
def ellipsoid():
    """Convex (no self-occlusion) and without rotational symmetry."""
    s = trimesh.creation.icosphere(subdivisions=4)
    return torchigd.Mesh(s.vertices * np.array([1.0, 0.6, 0.4]), s.faces, albedo=(0.9, 0.7, 0.5))


def _view(size):
    cam = torchigd.Camera.look_at(eye=(0.3, 0.5, 3.5), target=(0, 0, 0), fov=45, width=size, height=size)
    return cam, [torchigd.PointLight((2, 3, 4), 30.0), torchigd.PointLight((-3, 1, 2), (5.0, 10.0, 15.0))]


PARAMS = {
    "translation": torch.tensor([0.02, -0.03, 0.01], dtype=F64),
    "rotation": torch.tensor([0.3, -0.2, 0.5], dtype=F64),
    "camera_translation": torch.tensor([0.05, 0.02, -0.1], dtype=F64),
    "camera_rotation": torch.tensor([0.01, -0.03, 0.02], dtype=F64),
    "albedo": torch.tensor([0.6, 0.5, 0.4], dtype=F64),
    "light_intensity": torch.tensor([[30.0, 25.0, 20.0], [5.0, 10.0, 15.0]], dtype=F64),
    "light_position": torch.tensor([[2.0, 3.0, 4.0], [-3.0, 1.0, 2.0]], dtype=F64),
}


@pytest.mark.parametrize("key", [k for k in PARAMS if k != "translation"])
def test_gradcheck_each_parameter(ellipsoid, key):
    cam, lights = _view(14)
    base = {k: v for k, v in PARAMS.items() if k in ("translation", "rotation")}
    samples = torchigd.trace(ellipsoid, cam, {**base, key: PARAMS[key]}, lights=lights, spp=2, seed=7)

    def f(value):
        return torchigd.shade(samples, {**base, key: value})

    value = PARAMS[key].clone().requires_grad_(True)
    f(value).sum().backward()
    assert value.grad.abs().sum() > 0, f"the image does not depend on params[{key!r}]"
    assert gradcheck(f, (value.detach().clone().requires_grad_(True),), check_forward_ad=True)


def test_gradcheck_all_parameters_together(ellipsoid):
    cam, lights = _view(12)
    samples = torchigd.trace(ellipsoid, cam, PARAMS, lights=lights, spp=2, seed=3)
    keys = list(PARAMS)

    def f(*vals):
        return torchigd.shade(samples, dict(zip(keys, vals)))

    assert gradcheck(f, tuple(v.clone().requires_grad_(True) for v in PARAMS.values()), check_forward_ad=True)


def test_gradcheck_rotation_about_custom_pivot():
    s = trimesh.creation.icosphere(subdivisions=3)
    mesh = torchigd.Mesh(s.vertices * np.array([1.0, 0.6, 0.4]), s.faces, pivot=(0.3, -0.2, 0.1))
    cam, lights = _view(12)
    w = torch.tensor([0.2, 0.4, -0.3], dtype=F64)
    samples = torchigd.trace(mesh, cam, {"rotation": w}, lights=lights, spp=2)
    assert gradcheck(lambda r: torchigd.shade(samples, {"rotation": r}), (w.clone().requires_grad_(True),))


def test_rotation_about_pivot_is_rotation_plus_translation():
    s = trimesh.creation.icosphere(subdivisions=3)
    v = s.vertices * np.array([1.0, 0.6, 0.4])
    pivot = np.array([0.3, -0.2, 0.1])
    cam, lights = _view(24)
    w = torch.tensor([0.2, 0.4, -0.3], dtype=F64)
    R = torchigd.axis_angle_to_matrix(w).numpy()
    a = torchigd.render(torchigd.Mesh(v, s.faces, pivot=pivot), cam, {"rotation": w}, lights=lights, spp=4)
    b = torchigd.render(torchigd.Mesh(v, s.faces, pivot=(0, 0, 0)), cam,
                        {"rotation": w, "translation": torch.tensor(pivot - R @ pivot)}, lights=lights, spp=4)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("key, direction", [
    ("rotation", [1.0, 0, 0]), ("rotation", [0, 0, 1.0]),
    ("camera_translation", [1.0, 0, 0]), ("camera_translation", [0, 0, 1.0]),
    ("camera_rotation", [0, 1.0, 0]), ("camera_rotation", [0, 0, 1.0]),
])
def test_finite_differences(ellipsoid, key, direction):
    size = 48
    cam, lights = _view(size)
    w = smooth_weight(size, size, seed=4)
    d = torch.tensor(direction, dtype=F64)
    px_angle = 1.0 / cam.fx  # radians per pixel at the centre
    h = {"rotation": 0.5 * px_angle * 3.5, "camera_translation": 0.5 * 3.5 / cam.fx,
         "camera_rotation": 0.5 * px_angle}[key]
    if key == "camera_translation" and direction[2]:
        h *= 3.5  # toward the scene: the image grows by h/z
    grads = scalar_grad(ellipsoid, cam, lights, key, d, w, spp=32, seeds=range(4))
    fds = scalar_fd(ellipsoid, cam, lights, key, d, h, w, spp=128, seeds=range(100, 103))
    ok, diff, se = agree(grads, fds)
    print(f"{key} {direction}: interior {grads.mean():.4f}, FD {fds.mean():.4f}")
    assert ok, (grads, fds, diff, se)


@pytest.mark.parametrize("key", ["albedo", "light_intensity", "light_position"])
def test_shading_params_replace_the_scene_values(ellipsoid, key):
    cam, lights = _view(16)
    base = torchigd.render(ellipsoid, cam, {}, lights=lights, spp=2)
    same = {"albedo": torch.tensor(ellipsoid.albedo), "light_intensity": torch.tensor(
        np.stack([l.intensity for l in lights])), "light_position": torch.tensor(np.stack([l.position for l in lights]))}
    torch.testing.assert_close(torchigd.render(ellipsoid, cam, {key: same[key]}, lights=lights, spp=2), base.double())
    changed = torchigd.render(ellipsoid, cam, {key: same[key] * 1.5}, lights=lights, spp=2)
    assert not torch.allclose(changed, base.double())


def test_albedo_and_light_intensity_are_linear(ellipsoid):
    cam, lights = _view(16)
    a = torch.tensor([0.5, 0.5, 0.5], dtype=F64, requires_grad=True)
    img = torchigd.render(ellipsoid, cam, {"albedo": a}, lights=lights, spp=2)
    img.sum().backward()
    # the image is linear in the albedo: I = sum_c a_c dI/da_c
    assert float((a.grad * a.detach()).sum()) == pytest.approx(float(img.detach().sum()), rel=1e-9)


@pytest.mark.parametrize("spp", [2, 16])  # the two packet layouts; at 16 spp a band of a 20^2 image is one row
def test_batch_matches_single_renders(ellipsoid, spp):
    cam, lights = _view(20)
    t = torch.tensor([[[0.0, 0, 0]], [[0.1, 0, 0]], [[0, -0.2, 0.1]]], dtype=F64, requires_grad=True)  # (B, M, 3)
    r = torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    batch = torchigd.render(ellipsoid, cam, {"translation": t, "rotation": r}, lights=lights, spp=spp)
    assert batch.shape == (3, 20, 20, 3)
    for b in range(3):
        single = torchigd.render(ellipsoid, cam, {"translation": t[b, 0].detach(), "rotation": r}, lights=lights,
                                 spp=spp)
        assert torch.equal(batch[b].detach(), single)
    batch[1].sum().backward()
    assert t.grad[1].abs().sum() > 0 and torch.all(t.grad[0] == 0) and torch.all(t.grad[2] == 0)


def test_batch_of_camera_poses_with_two_meshes(ellipsoid):
    cam, lights = _view(16)
    ct = torch.tensor([[[0.0, 0, 0]], [[0.2, 0, 0]]], dtype=F64)  # (B, V, 3), one camera
    tr = torch.tensor([[[-0.5, 0, 0], [0.5, 0, 0]], [[-0.5, 0, 0], [0.6, 0, 0]]], dtype=F64)
    out = torchigd.render([ellipsoid, ellipsoid], cam, {"camera_translation": ct, "translation": tr}, lights=lights,
                          spp=1)
    assert out.shape == (2, 16, 16, 3)
    single = torchigd.render([ellipsoid, ellipsoid], cam, {"camera_translation": ct[1, 0], "translation": tr[1]},
                             lights=lights, spp=1)
    assert torch.equal(out[1], single)


@pytest.mark.parametrize("params, match", [
    ({"rotation": torch.zeros(2)}, "rotation.*shape"),
    ({"rotation": torch.zeros(2, 3, 3)}, "rotation.*shape"),
    ({"rotation": torch.tensor([0.0, float("nan"), 0])}, "rotation.*NaN"),
    ({"camera_rotation": torch.zeros(4)}, "camera_rotation.*shape"),
    ({"camera_translation": torch.tensor([float("inf"), 0, 0])}, "camera_translation.*Inf"),
    ({"translation": torch.zeros(2, 1, 3), "rotation": torch.zeros(3, 1, 3)}, "batch size"),
    ({"albedo": torch.zeros(2)}, "albedo.*shape"),
    ({"light_intensity": torch.tensor([-1.0])}, "light_intensity.*non-negative"),
    ({"light_position": torch.zeros(2, 2)}, "light_position.*shape"),
])
def test_bad_pose_params(ellipsoid, params, match):
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=8, height=8)
    with pytest.raises(ValueError, match=match):
        torchigd.render(ellipsoid, cam, params, lights=[torchigd.PointLight((1, 1, 1), 1.0)], spp=1)


def test_bad_pivot():
    with pytest.raises(ValueError, match="pivot"):
        torchigd.Mesh(np.eye(3), [[0, 1, 2]], pivot=(1.0, 2.0))
    with pytest.raises(ValueError, match="pivot.*NaN"):
        torchigd.Mesh(np.eye(3), [[0, 1, 2]], pivot=(1.0, 2.0, math.nan))


def test_axis_angle_matrix():
    w = torch.tensor([0.3, -0.4, 1.2], dtype=F64)
    R = torchigd.axis_angle_to_matrix(w)
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=F64))
    torch.testing.assert_close(R @ w, w)  # the axis is fixed
    theta = float(w.norm())
    assert float(torch.trace(R)) == pytest.approx(1 + 2 * math.cos(theta))
    z = torch.zeros(3, dtype=F64, requires_grad=True)
    R0 = torchigd.axis_angle_to_matrix(z)
    R0[0, 1].backward()
    assert torch.isfinite(z.grad).all() and z.grad[2] == pytest.approx(-1.0)


@pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-3, 0.5, 3.0, math.pi - 1e-6])
def test_render_rotations_are_the_torch_formula_in_one_node(scale):
    """params' rotations go through one fused node (the C++ Rodrigues and its Jacobian): the same
    matrices, gradients and tangents as axis_angle_to_matrix, at zero, in its Taylor range and near pi."""
    from torchigd.rotations import _Rodrigues, rotation_matrices

    gen = torch.Generator().manual_seed(3)
    w = torch.randn(4, 2, 3, dtype=F64, generator=gen)
    w = (scale * w / w.norm(dim=-1, keepdim=True)).requires_grad_()
    R0, R1 = torchigd.axis_angle_to_matrix(w), rotation_matrices(w)
    assert R1.grad_fn is not None and R1.grad_fn.name() == "_RodriguesBackward"
    torch.testing.assert_close(R1, R0, rtol=0, atol=2e-15)
    g = torch.randn(R0.shape, dtype=F64, generator=gen)
    (g0,) = torch.autograd.grad(R0, w, g)
    (g1,) = torch.autograd.grad(R1, w, g)
    torch.testing.assert_close(g1, g0, rtol=1e-12, atol=1e-15)
    x = w.detach()[:1].requires_grad_()
    assert gradcheck(_Rodrigues.apply, (x,), check_forward_ad=True)
    assert torch.autograd.gradgradcheck(_Rodrigues.apply, (x,))  # create_graph differentiates the torch formula
    # torch.func sees the torch formula; a tensor without grad skips autograd altogether
    torch.testing.assert_close(torch.func.vmap(rotation_matrices)(w.detach()), R0.detach(), rtol=0, atol=2e-15)
    assert rotation_matrices(w.detach()).grad_fn is None


def test_render_rotations_cast_and_reshape_inside_their_one_node():
    """A float32 (3,) rotation becomes float64 (1, 1, 3, 3) matrices in that one node: the values of the
    torch formula on the widened vector, and a float32 gradient of the user's shape, forward mode too."""
    from torchigd.rotations import _Rodrigues, rotation_matrices

    w = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float32, requires_grad=True)
    R = rotation_matrices(w, (1, 1, 3))
    assert R.shape == (1, 1, 3, 3) and R.dtype == F64 and R.grad_fn.name() == "_RodriguesBackward"
    w64 = w.detach().double().requires_grad_()
    R0 = torchigd.axis_angle_to_matrix(w64.reshape(1, 1, 3))
    torch.testing.assert_close(R, R0, rtol=0, atol=2e-15)
    g = torch.randn(1, 1, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    (g1,) = torch.autograd.grad(R, w, g)
    (g0,) = torch.autograd.grad(R0, w64, g)
    assert g1.dtype == torch.float32 and g1.shape == (3,)
    torch.testing.assert_close(g1, g0.float(), rtol=1e-6, atol=1e-7)
    x = torch.tensor([0.3, -0.2, 0.1], dtype=F64, requires_grad=True)
    assert gradcheck(lambda v: _Rodrigues.apply(v, (1, 3)), (x,), check_forward_ad=True)


@pytest.mark.parametrize("who", ["", "camera_"])
@pytest.mark.parametrize("dtype,shape", [(torch.float32, (3,)), (F64, (1, 3)), (F64, (2, 1, 3))])
def test_render_takes_the_users_poses_as_they_are_in_one_node(ellipsoid, monkeypatch, dtype, shape, who):
    """In eager reverse mode the render's node takes the user's mesh or camera translation and rotation
    themselves (their cast, reshape, Rodrigues map and the camera's product with its own rotation inside
    it): its inputs are the leaves, and the image and gradients are bit for bit those of the chain of
    nodes (cast, view, _Rodrigues, expand, bmm, add) it replaces."""
    from torchigd import params as params_module

    cam, lights = _view(16)
    cam = torchigd.Camera.look_at((0.4, 0.3, 3.5), (0, 0, 0), fov=40, width=16, height=16) if who else cam
    gen = torch.Generator().manual_seed(5)
    t0 = (0.05 * torch.randn(shape, dtype=F64, generator=gen)).to(dtype)
    w0 = (0.2 * torch.randn(shape, dtype=F64, generator=gen)).to(dtype)

    def run():
        t, w = t0.clone().requires_grad_(), w0.clone().requires_grad_()
        img = torchigd.render(ellipsoid, cam, {who + "translation": t, who + "rotation": w}, lights=lights, spp=4)
        (img * torch.linspace(0, 1, img.numel(), dtype=img.dtype).reshape(img.shape)).sum().backward()
        return img.detach(), t.grad, w.grad, img.grad_fn

    img1, gt1, gw1, fn = run()
    assert fn.name() == "SqueezeBackward2" and fn.next_functions[0][0].name() == "EstimatorDirectBackward"
    assert all(f.name().endswith("AccumulateGrad") for f, _ in fn.next_functions[0][0].next_functions if f is not None)
    assert gt1.dtype == dtype and gt1.shape == shape and gw1.dtype == dtype and gw1.shape == shape
    monkeypatch.setattr(params_module, "_takes_direct", lambda *a: False)
    img0, gt0, gw0, fn0 = run()
    assert fn0.next_functions[0][0].name() == "EstimatorJvpBackward"
    assert torch.equal(img1, img0) and torch.equal(gt1, gt0) and torch.equal(gw1, gw0)
    assert torch.count_nonzero(gt1) == gt1.numel() and torch.count_nonzero(gw1) == gw1.numel()


@pytest.mark.parametrize("scene_key", ["camera_translation", "light_position", "light_intensity"])
def test_pose_gradients_are_the_same_whether_or_not_the_scene_is_differentiated(ellipsoid, scene_key):
    """A pose fit's backward leaves out the camera's, the lights' and the background's sums
    (Settings.scene_grad); the mesh's own gradients must come out the same, bit for bit, as in a
    backward that also makes the scene's (two lights: each light's term feeds the pose)."""
    cam, lights = _view(24)
    grads = []
    for with_scene in (False, True):
        t = PARAMS["translation"].clone().requires_grad_(True)
        w = PARAMS["rotation"].clone().requires_grad_(True)
        params = {"translation": t, "rotation": w}
        if with_scene:  # the scene's own values: the same image, now differentiable in them too
            own = {"camera_translation": torch.zeros(3, dtype=F64),
                   "light_position": torch.tensor([list(lt.position) for lt in lights], dtype=F64),
                   "light_intensity": torch.tensor([list(lt.intensity) for lt in lights], dtype=F64)}
            extra = own[scene_key].requires_grad_(True)
            params[scene_key] = extra
        img = torchigd.render(ellipsoid, cam, params, lights=lights, spp=4, seed=5, terms="interior")
        (img * smooth_weight(24, 24)).sum().backward()
        grads.append(torch.cat([t.grad, w.grad]))
    assert grads[0].abs().min() > 0 and extra.grad.abs().sum() > 0
    assert torch.equal(grads[0], grads[1]), grads
