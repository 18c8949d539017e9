"""Issue 14: many cameras in one call, differentiable intrinsics, K-tangent
Jacobians, the Levenberg-Marquardt pose solver and torch.distributed fits."""
import math
import os
import sys
import tempfile

import numpy as np
import pytest
import torch
import trimesh

import torchigd
from conftest import smooth_weight
from torchigd.finite_differences import F64, agree, scalar_fd, scalar_grad
from torchigd.optim import LevenbergMarquardt

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
import distributed_fit  # noqa: E402


def _polytope():
    pts = np.random.default_rng(7).normal(size=(40, 3)) * [1.0, 0.7, 0.5]
    hull = trimesh.convex.convex_hull(pts)
    return torchigd.Mesh(hull.vertices, hull.faces, albedo=(0.8, 0.7, 0.6))


def _cams(size, count=3, dist=5.0):
    return [torchigd.Camera.look_at((dist * math.sin(a), 0.8, dist * math.cos(a)), (0, 0, 0), fov=30, width=size,
                                    height=size) for a in np.linspace(-0.6, 0.6, count)]


LIGHTS = [torchigd.PointLight((3, 4, 5), 60.0), torchigd.AmbientLight(0.05)]


@pytest.mark.parametrize("spp", [2, 16])  # packets of 16 pixels, or of a pixel's own samples (bands of one row)
def test_cameras_in_one_call_equal_per_camera_renders_bit_for_bit(spp):
    mesh, cams = _polytope(), _cams(20)
    t = torch.tensor([[[0.1, 0, 0]], [[0, 0.2, 0]]], dtype=F64)  # a batch of 2 poses
    ct = torch.tensor([[0.0, 0.1, 0], [0.05, 0, 0], [0, 0, 0.1]], dtype=F64)  # one offset per view
    out = torchigd.render(mesh, cams, {"translation": t, "camera_translation": ct}, lights=LIGHTS, spp=spp,
                          outputs=("rgb", "mask"))
    assert out["rgb"].shape == (2, 3, 20, 20, 3) and out["mask"].shape == (2, 3, 20, 20)
    for b in range(2):
        for v, cam in enumerate(cams):
            one = torchigd.render(mesh, cam, {"translation": t[b, 0], "camera_translation": ct[v]}, lights=LIGHTS,
                                  spp=spp, outputs=("rgb", "mask"))
            assert torch.equal(out["rgb"][b, v], one["rgb"]) and torch.equal(out["mask"][b, v], one["mask"])


def test_view_gradients_equal_per_view_gradients():
    mesh, cams = _polytope(), _cams(16)
    w = smooth_weight(16, 16)
    ct = torch.zeros(3, 3, dtype=F64, requires_grad=True)
    t = torch.zeros(3, dtype=F64, requires_grad=True)
    (torchigd.render(mesh, cams, {"camera_translation": ct, "translation": t}, lights=LIGHTS, spp=2) * w).sum().backward()
    total = torch.zeros(3, dtype=F64)
    for v, cam in enumerate(cams):
        c1, t1 = torch.zeros(3, dtype=F64, requires_grad=True), torch.zeros(3, dtype=F64, requires_grad=True)
        (torchigd.render(mesh, cam, {"camera_translation": c1, "translation": t1}, lights=LIGHTS, spp=2) * w).sum().backward()
        assert torch.allclose(ct.grad[v], c1.grad, rtol=1e-12)
        total += t1.grad
    assert torch.allclose(t.grad, total, rtol=1e-12)


@pytest.mark.parametrize("key, direction, step", [("camera_focal", [1.0, 1.0], 0.3), ("camera_principal", [1.0, -0.5], 0.25)])
def test_intrinsics_gradients_match_finite_differences(key, direction, step):
    mesh = _polytope()
    cam = _cams(48, 1)[0]
    base = {key: torch.tensor([cam.fx, cam.fy] if key == "camera_focal" else [cam.cx, cam.cy], dtype=F64)}
    d = torch.tensor(direction, dtype=F64)
    w = smooth_weight(48, 48, seed=5)
    grads = scalar_grad([mesh], cam, LIGHTS, key, d, w, spp=16, seeds=range(4), base=base)
    fds = scalar_fd([mesh], cam, LIGHTS, key, d, step, w, spp=64, seeds=range(100, 104), base=base)
    ok, diff, se = agree(grads, fds)
    print(f"{key}: {grads.mean():.3f} vs FD {fds.mean():.3f}")
    assert ok, (grads, fds, diff, se)


def test_k_tangent_jacobian_equals_k_jvps_and_finite_differences():
    mesh, cam = _polytope(), _cams(24, 1)[0]
    t0, r0 = torch.tensor([0.02, 0, 0], dtype=F64), torch.tensor([0, 0.1, 0], dtype=F64)

    def image(t, r):
        return torchigd.render(mesh, cam, {"translation": t, "rotation": r}, lights=LIGHTS, spp=8)

    Jt, Jr = torchigd.jacobian(image, [t0, r0])
    assert Jt.shape == (24, 24, 3, 3) and Jr.shape == (24, 24, 3, 3)
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = 1.0
        jt = torchigd.gradient_image(mesh, cam, {"translation": t0, "rotation": r0}, "translation", direction=e,
                                     lights=LIGHTS, spp=8)
        jr = torchigd.gradient_image(mesh, cam, {"translation": t0, "rotation": r0}, "rotation", direction=e,
                                     lights=LIGHTS, spp=8)
        assert torch.allclose(Jt[..., k], jt, atol=1e-12) and torch.allclose(Jr[..., k], jr, atol=1e-12)
    w = smooth_weight(24, 24, seed=1)
    d = torch.tensor([1.0, 0.5, -0.3], dtype=F64)
    fds = scalar_fd([mesh], cam, LIGHTS, "translation", d, 0.5 * 5 / cam.fx, w, spp=256, seeds=range(100, 103),
                    base={"rotation": r0, "translation": t0})
    lin = [float(((torchigd.jacobian(lambda t: torchigd.render(mesh, cam, {"translation": t, "rotation": r0},
                                                               lights=LIGHTS, spp=8, seed=s), [t0])[0] @ d) * w).sum())
           for s in range(4)]
    assert agree(np.array(lin), fds)[0], (lin, fds)


def _camera_problem(size=64):
    """The ill-conditioned case: one view of a convex polytope, the camera off by 7.5% of its distance and 4 degrees."""
    mesh, dist = _polytope(), 5.0
    cam = torchigd.Camera.look_at((0.5, 0.8, dist), (0, 0, 0), fov=30, width=size, height=size)
    target = torchigd.render(mesh, cam, {}, lights=LIGHTS, spp=256, seed=999).double()
    rng = np.random.default_rng(7)
    rng.normal(size=(40, 3))
    d = rng.normal(size=3)
    ax = rng.normal(size=3)
    ct = torch.tensor(0.075 * dist * d / np.linalg.norm(d))
    cr = torch.tensor(ax / np.linalg.norm(ax) * math.radians(4))
    return mesh, cam, target, ct, cr, dist


def test_levenberg_marquardt_recovers_an_ill_conditioned_camera_pose():
    mesh, cam, target, ct, cr, dist = _camera_problem()
    opt = LevenbergMarquardt([ct, cr], pyramid=3)
    step = {"k": 0}

    def residual(ct, cr):
        return torchigd.render(mesh, cam, {"camera_translation": ct, "camera_rotation": cr}, lights=LIGHTS, spp=16,
                               seed=step["k"]) - target

    for k in range(30):
        step["k"] = k
        opt.step(residual)
    t_err, r_err = float(ct.norm()) / dist, math.degrees(float(cr.norm()))
    print(f"LM camera pose after 30 steps: {t_err:.4f} of the distance, {r_err:.3f} degrees")
    assert t_err < 0.005 and r_err < 0.2
    assert all(h["accepted"] for h in opt.history[:5])


def test_levenberg_marquardt_stays_finite_once_no_step_improves():
    # at an exact minimum no step can lower the objective: every try is rejected, step after step
    # (as at a render's noise floor, found in a 20-step Spot fit that then raised on NaN params);
    # the damping must stay finite and the params where they are
    c = torch.tensor([0.3, -0.2, 0.1])
    x = c.clone()
    opt = LevenbergMarquardt([x], max_tries=10)
    for _ in range(12):
        opt.step(lambda x: 2.0 * (x - c))
    assert not any(h["accepted"] for h in opt.history)
    assert math.isfinite(opt.lam) and math.isfinite(opt.nu), (opt.lam, opt.nu)
    assert torch.equal(x, c)


def test_robust_losses_resist_outliers_and_bad_options_are_named():
    mesh = _polytope()
    cam = torchigd.Camera.look_at((0.5, 0.8, 5.0), (0, 0, 0), fov=30, width=48, height=48)
    target = torchigd.render(mesh, cam, {}, lights=LIGHTS, spp=256, seed=999).double().clone()
    target[10:22, 24:34] = 1.0  # something in front of the object in the photo: outliers
    errors = {}
    for robust in ("l2", "huber"):
        t, r = torch.tensor([0.15, -0.1, 0.1], dtype=F64), torch.tensor([0.05, -0.08, 0.03], dtype=F64)
        opt = LevenbergMarquardt([t, r], robust=robust, robust_scale=0.05)
        for k in range(12):
            opt.step(lambda t, r: torchigd.render(mesh, cam, {"translation": t, "rotation": r}, lights=LIGHTS,
                                                  spp=16, seed=k) - target)
        errors[robust] = float(t.norm())
    print(f"pose error with an occluder in the target: l2 {errors['l2']:.4f}, huber {errors['huber']:.4f}")
    assert errors["huber"] < 0.25 * errors["l2"]
    ct = torch.zeros(3, dtype=F64)
    for bad, match in ((dict(damping=-1), "damping"), (dict(robust="cauchy"), "robust"), (dict(pyramid=0), "pyramid")):
        with pytest.raises(ValueError, match=match):
            LevenbergMarquardt([ct.clone()], **bad)
    with pytest.raises(ValueError, match="image"):
        LevenbergMarquardt([ct.clone()], pyramid=2).step(lambda c: c.sum().reshape(1))


@pytest.mark.parametrize("method", ["lm", "adam"])
def test_a_fit_split_over_two_processes_equals_the_single_process_fit(method, tmp_path):
    init = "file://" + os.path.join(tempfile.mkdtemp(), "rendezvous")
    res = distributed_fit.run_spawned(2, method, str(tmp_path / "out.pt"), init)
    t, r = distributed_fit.fit(0, 1, method)
    # the partial sums of the two ranks add in another order: equal to rounding, not bit for bit
    assert torch.allclose(res["t"], t, rtol=1e-9, atol=1e-12) and torch.allclose(res["r"], r, rtol=1e-9, atol=1e-12)
    assert float(t.norm()) < 0.01  # and the fit itself converged
