"""Issue 13: outputs beyond rgb from the same samples: mask, depth, normal,
uv and ids; their gradients through the same interior and boundary terms."""
import os
import sys

import numpy as np
import pytest
import torch
import trimesh
from torch.autograd import gradcheck

import torchigd
from conftest import smooth_weight
from torchigd.finite_differences import F64, agree

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
import scenes  # noqa: E402


def _loss_fd(meshes, cam, output, key, d, h, w, spp, seeds, **kw):
    out = []
    for s in seeds:
        vals = [float((torchigd.render(meshes, cam, {key: sg * h * d}, spp=spp, seed=s, outputs=(output,),
                                       **kw)[output].double() * w).sum()) for sg in (1, -1)]
        out.append((vals[0] - vals[1]) / (2 * h))
    return np.array(out)


def _loss_grad(meshes, cam, output, key, d, w, spp, seeds, **kw):
    out = []
    for s in seeds:
        x = torch.zeros_like(d, requires_grad=True)
        (torchigd.render(meshes, cam, {key: x}, spp=spp, seed=s, outputs=(output,), **kw)[output] * w).sum().backward()
        out.append(float((x.grad * d).sum()))
    return np.array(out)


# ---- forward against ray casting ----------------------------------------------------------------------

def test_mask_and_depth_match_trimesh_ray_casts():
    tm = trimesh.load(os.path.join(os.path.dirname(__file__), "..", "examples", "data", "bunny.obj"), process=False,
                      force="mesh")
    mesh = torchigd.Mesh(tm.vertices, tm.faces)
    lo, hi = mesh.bounds()
    c, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cam = torchigd.Camera.look_at(c + [0, 0, 2.0 * size], c, fov=30, width=48, height=48)
    out = torchigd.render(mesh, cam, {}, spp=256, filter="box", outputs=("mask", "depth"))
    # reference: 64 jittered rays per pixel through trimesh (embreex)
    rng = np.random.default_rng(0)
    rows, cols = np.mgrid[0:48, 0:48]
    hits = np.zeros((48, 48))
    zsum = np.zeros((48, 48))
    for _ in range(64):
        u, v = cols + rng.random((48, 48)), rows + rng.random((48, 48))
        d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1).reshape(-1, 3)
        o = np.tile(cam.position, (len(d), 1))
        tri, ray, loc = tm.ray.intersects_id(o, d @ cam.rotation.T, multiple_hits=False, return_locations=True)
        hits.reshape(-1)[ray] += 1
        zsum.reshape(-1)[ray] += (loc - cam.position) @ cam.rotation[:, 2]
    ref_mask, ref_depth = hits / 64, zsum / 64
    full, empty = ref_mask == 1, ref_mask == 0
    # "away from edges": not next to a pixel the reference sees partly covered (a pixel of coverage
    # 0.99 looks full to 64 random rays about half the time)
    edge = ~(full | empty)
    near = np.zeros_like(edge)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(np.roll(edge, dy, 0), dx, 1)
    mask = out["mask"].double().numpy()
    judged = ~near
    assert judged.mean() > 0.7  # most of the image is judged
    agree_px = np.mean((np.where(full, mask > 0.999, True) & np.where(empty, mask == 0, True))[judged])
    assert agree_px >= 0.995, agree_px
    rel = np.abs(out["depth"].double().numpy()[full] - ref_depth[full]) / ref_depth[full]
    print(f"mask agreement {agree_px:.4f}; depth relative error mean {rel.mean():.2e}, max {rel.max():.2e}")
    assert rel.mean() <= 1e-3


def test_normals_ids_and_uv_come_from_the_same_samples():
    s = trimesh.creation.icosphere(subdivisions=3)
    uv = np.stack([s.vertices[:, 0] * 0.5 + 0.5, s.vertices[:, 1] * 0.5 + 0.5], 1)
    mesh = torchigd.Mesh(s.vertices, s.faces, uv=uv, smooth=True)
    cam = torchigd.Camera.look_at((0, 0, 3), (0, 0, 0), fov=40, width=32, height=32)
    out = torchigd.render([mesh, scenes.quad((0, 0, -2), (3, 0, 0), (0, 3, 0))], cam, {}, spp=16,
                          outputs=("rgb", "mask", "depth", "normal", "uv", "mesh_id", "face_id"))
    assert out["normal"].shape == (32, 32, 3) and out["uv"].shape == (32, 32, 2) and out["mesh_id"].dtype == torch.int32
    centre = out["normal"][16, 16].double()
    assert torch.allclose(centre / centre.norm(), torch.tensor([0, 0, 1.0], dtype=F64), atol=0.05)  # facing the camera
    assert int(out["mesh_id"][16, 16]) == 0 and int(out["mesh_id"][0, 0]) == 1  # the sphere, then the wall behind
    hit = torchigd.intersect(mesh, cam.rays()[0][16:17, 16].numpy(), cam.rays()[1][16:17, 16].numpy())
    assert int(out["face_id"][16, 16]) == int(hit["face"][0])
    assert float(out["uv"][16, 16, 0]) == pytest.approx(0.5, abs=0.03)
    empty = torchigd.render(mesh, cam, {"translation": torch.tensor([10.0, 0, 0])}, spp=1, outputs=("mesh_id", "depth"))
    assert int(empty["mesh_id"].max()) == -1 and float(empty["depth"].abs().max()) == 0


def test_camera_rays_go_through_pixel_centres():
    cam = torchigd.Camera.look_at((0.3, 0.2, 3), (0, 0, 0), fov=40, width=20, height=12)
    o, d = cam.rays()
    assert o.shape == d.shape == (12, 20, 3)
    uv, front = cam.project(o + 2.5 * d)
    rows, cols = torch.meshgrid(torch.arange(12) + 0.5, torch.arange(20) + 0.5, indexing="ij")
    assert front.all() and torch.allclose(uv, torch.stack([cols, rows], -1).double(), atol=1e-9)


# ---- exact derivatives of the estimator -------------------------------------------------------------------

@pytest.mark.parametrize("output", ["mask", "depth", "normal"])
@pytest.mark.parametrize("key", ["translation", "rotation", "camera_translation"])
def test_gradcheck_of_each_output(output, key):
    s = trimesh.creation.icosphere(subdivisions=2)
    mesh = torchigd.Mesh(s.vertices * [1.0, 0.6, 0.4], s.faces, smooth=output == "normal")
    cam = torchigd.Camera.look_at((0.3, 0.5, 3.5), (0, 0, 0), fov=45, width=10, height=10)
    x0 = torch.tensor([0.02, -0.03, 0.01], dtype=F64)
    samples = torchigd.trace(mesh, cam, {key: x0}, spp=2, seed=3, outputs=(output,))

    def f(x):
        return torchigd.shade(samples, {key: x}, outputs=(output,))[output]

    x = x0.clone().requires_grad_(True)
    f(x).sum().backward()
    assert x.grad.abs().sum() > 0
    assert gradcheck(f, (x0.clone().requires_grad_(True),), check_forward_ad=True)


@pytest.mark.parametrize("outputs", [("rgb", "mask"), ("rgb", "mask", "depth"), ("rgb", "normal")])
def test_gradcheck_of_rgb_with_other_outputs(outputs):
    """4, 5 and 6 channels a pixel: the splat and the gather have code of their own for each."""
    s = trimesh.creation.icosphere(subdivisions=2)
    mesh = torchigd.Mesh(s.vertices * [1.0, 0.6, 0.4], s.faces, smooth=True)
    cam = torchigd.Camera.look_at((0.3, 0.5, 3.5), (0, 0, 0), fov=45, width=10, height=10)
    lights = [torchigd.PointLight((1.0, 2.0, 3.0), 10.0)]
    x0 = torch.tensor([0.02, -0.03, 0.01], dtype=F64)
    samples = torchigd.trace(mesh, cam, {"translation": x0}, lights=lights, spp=2, seed=3, outputs=outputs)

    def f(x):
        out = torchigd.shade(samples, {"translation": x}, outputs=outputs)
        return torch.cat([out[o].reshape(-1) * (k + 1) for k, o in enumerate(outputs)])

    assert gradcheck(f, (x0.clone().requires_grad_(True),), check_forward_ad=True)


# ---- true derivatives ---------------------------------------------------------------------------------------

def _convex():
    s = trimesh.creation.icosphere(subdivisions=4)
    return [torchigd.Mesh(s.vertices * [0.5, 0.35, 0.25], s.faces)]


CASES = {
    "convex, translation": (_convex, "translation", [1.0, 0.3, 0.0], 2.4),
    "convex, rotation": (_convex, "rotation", [0.2, 1.0, 0.3], 2.4 / 0.3),
    "convex, camera": (_convex, "camera_translation", [0.3, 1.0, 0.0], 2.4),
    "bunny (self-occluding), rotation": (lambda: [scenes.unit_bunny()], "rotation", [0.0, 1.0, 0.0], 2.4 / 0.3),
    "bunny (self-occluding), translation": (lambda: [scenes.unit_bunny()], "translation", [0.0, 0.0, 1.0], 2.4),
}


@pytest.mark.parametrize("output", ["mask", "depth"])
@pytest.mark.parametrize("name", list(CASES))
def test_mask_and_depth_gradients_match_finite_differences(name, output):
    make, key, direction, scale = CASES[name]
    meshes = make()
    cam = scenes._camera(48, eye=(1.2, 0.8, 1.8))
    d = torch.tensor(direction, dtype=F64)
    w = smooth_weight(48, 48, seed=3)[..., 0]
    h = 0.5 * scale / cam.fx
    grads = _loss_grad(meshes, cam, output, key, d, w, spp=16, seeds=range(4))
    fds = _loss_fd(meshes, cam, output, key, d, h, w, spp=64, seeds=range(100, 104))
    interior = _loss_grad(meshes, cam, output, key, d, w, spp=16, seeds=range(2), terms="interior")
    ok, diff, se = agree(grads, fds)
    print(f"{name}, {output}: auto {grads.mean():.3f}, interior {interior.mean():.3f}, FD {fds.mean():.3f}")
    assert ok, (grads, fds, diff, se)


@pytest.mark.parametrize("output", ["mask", "depth"])
def test_in_front_of_a_wall_mask_and_depth_need_the_occlusion_term(output):
    sc = scenes.bunny_wall(48)
    w = smooth_weight(48, 48, seed=3)[..., 0]
    kw = dict(spp=16, seeds=range(4))
    grads = _loss_grad(sc.meshes, sc.cam, output, sc.key, sc.direction, w, **kw)
    interior = _loss_grad(sc.meshes, sc.cam, output, sc.key, sc.direction, w, terms="interior", **kw)
    fds = _loss_fd(sc.meshes, sc.cam, output, sc.key, sc.direction, sc.step, w, spp=64, seeds=range(100, 104))
    print(f"bunny before a wall, {output}: auto {grads.mean():.3f}, interior {interior.mean():.3f}, FD {fds.mean():.3f}")
    assert agree(grads, fds)[0], (grads, fds)
    assert not agree(interior, fds)[0]  # the occluded wall's value against the background is what the interior misses


def test_explain_decides_per_output():
    sc = scenes.bunny_wall(24)
    p = {"translation": torch.zeros(2, 3, requires_grad=True)}
    rgb = torchigd.explain(sc.meshes, sc.cam, p, lights=sc.lights)
    mask = torchigd.explain(sc.meshes, sc.cam, p, lights=sc.lights, outputs=("mask",))
    assert rgb.terms == ["interior", "primary", "shadow"]
    assert mask.terms == ["interior", "primary"] and any("only rgb has shadows" in r for r in mask.reasons)
    alone = torchigd.explain(scenes.sphere(0.3), sc.cam, {"translation": torch.zeros(3, requires_grad=True)},
                             lights=sc.lights, outputs=("mask", "depth"))
    assert alone.terms == ["interior"]  # against the constant background every output is exact


def test_outputs_are_deterministic_across_thread_counts():
    sc = scenes.bunny_wall(24)
    grads = []
    for threads in (1, 2):
        t = torch.zeros(2, 3, dtype=F64, requires_grad=True)
        out = torchigd.render(sc.meshes, sc.cam, {"translation": t}, lights=sc.lights, spp=4, threads=threads,
                              outputs=("rgb", "mask", "depth", "normal", "mesh_id"))
        sum((out[k].double() * (i + 1)).sum() for i, k in enumerate(("rgb", "mask", "depth", "normal"))).backward()
        grads.append((t.grad, {k: v.clone() for k, v in out.items()}))
    assert torch.equal(grads[0][0], grads[1][0])
    assert all(torch.equal(grads[0][1][k], grads[1][1][k]) for k in grads[0][1])


def test_bad_outputs_are_named():
    sc = scenes.bunny_wall(8)
    for bad, err in ((("rgb", "albedo"), ValueError), (("mask", "mask"), ValueError), ((), TypeError), (3, TypeError)):
        with pytest.raises(err, match="outputs"):
            torchigd.render(sc.meshes, sc.cam, {}, lights=sc.lights, spp=1, outputs=bad)
