"""Issue 11: the conventions users of a torch op expect. The OpenCV pixel
convention, torch.func and torch.compile, no silent second derivatives, no
guessed batches, no dropped gradients, pickling, rotation helpers."""
import copy
import io
import math
import multiprocessing as mp
import pickle
import warnings

import numpy as np
import pytest
import torch
import trimesh

import torchigd
from conftest import smooth_weight
from torchigd.finite_differences import F64

import workers


def _scene(size=16):
    s = trimesh.creation.icosphere(subdivisions=3)
    mesh = torchigd.Mesh(s.vertices * [1.0, 0.7, 0.5], s.faces)
    cam = torchigd.Camera.look_at((0.3, 0.2, 4), (0, 0, 0), fov=40, width=size, height=size)
    return mesh, cam, [torchigd.PointLight((2, 3, 4), 30.0)]


# ---- 1. the OpenCV pixel convention -------------------------------------------------------------

def test_from_opencv_puts_a_point_at_the_pixel_opencv_says():
    """The issue's reproduction: K = [[50, 0, 2], [0, 50, 2], [0, 0, 1]], 5x5, a tiny sphere on the axis."""
    K = np.array([[50.0, 0, 2], [0, 50.0, 2], [0, 0, 1]])
    cam = torchigd.Camera.from_opencv(K, np.eye(3), np.zeros(3), 5, 5)
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    tiny = torchigd.Mesh(s.vertices + [0, 0, 5.0], s.faces)
    img = torchigd.render(tiny, cam, {}, lights=[torchigd.AmbientLight(1.0)], spp=64, filter="box")[..., 0]
    assert img[2, 2] > 0
    img[2, 2] = 0
    assert float(img.abs().max()) == 0  # nothing in (1, 1), (1, 2), (2, 1)
    uv, front = cam.project(np.array([[0.0, 0.0, 5.0]]))
    assert front[0] and np.allclose(uv[0], [2.5, 2.5])  # pixel (2, 2)'s centre in the corner convention


def test_opencv_round_trip_and_projection_formula():
    rng = np.random.default_rng(3)
    K = np.array([[420.0, 0, 311.3], [0, 415.0, 243.9], [0, 0, 1]])
    R = torchigd.axis_angle_to_matrix(torch.tensor([0.2, -0.3, 0.1], dtype=F64)).numpy()
    t = np.array([0.1, -0.2, 4.0])
    cam = torchigd.Camera.from_opencv(K, R, t, 640, 480)
    K2, R2, t2 = cam.to_opencv()
    np.testing.assert_allclose(K2, K, atol=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    again = torchigd.Camera.from_opencv(K2, R2, t2, 640, 480)
    assert (again.fx, again.fy, again.cx, again.cy) == (cam.fx, cam.fy, cam.cx, cam.cy)
    assert np.allclose(again.rotation, cam.rotation, atol=1e-14) and np.allclose(again.position, cam.position, atol=1e-14)
    pts = rng.normal(size=(6, 3))
    xc = pts @ R.T + t  # OpenCV: x_cam = R x + t, then u = fx x/z + cx with pixel centres at integers
    u_cv = np.stack([K[0, 0] * xc[:, 0] / xc[:, 2] + K[0, 2], K[1, 1] * xc[:, 1] / xc[:, 2] + K[1, 2]], 1)
    uv, front = cam.project(pts)
    np.testing.assert_allclose(uv, u_cv + 0.5, atol=1e-9)
    assert front.all()
    behind = cam.project(np.array([cam.position - 2 * cam.rotation[:, 2]]))
    assert not behind[1][0] and np.isnan(behind[0][0]).all()


def test_project_agrees_with_the_rendered_position_and_is_differentiable():
    K = np.array([[90.0, 0, 30.7], [0, 95.0, 21.2], [0, 0, 1]])
    R = torchigd.axis_angle_to_matrix(torch.tensor([0.05, 0.1, -0.02], dtype=F64)).numpy()
    cam = torchigd.Camera.from_opencv(K, R, np.array([0.0, 0.0, 2.0]), 64, 48)
    centre = np.array([0.13, -0.07, 1.5])
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    tiny = torchigd.Mesh(s.vertices + centre, s.faces)
    mask = torchigd.render(tiny, cam, {}, spp=256, outputs=("mask",))["mask"].double()
    rows, cols = torch.meshgrid(torch.arange(48, dtype=F64) + 0.5, torch.arange(64, dtype=F64) + 0.5, indexing="ij")
    centroid = torch.stack([(mask * cols).sum(), (mask * rows).sum()]) / mask.sum()
    p = torch.tensor(centre, requires_grad=True)
    uv, front = cam.project(p)
    assert bool(front) and torch.allclose(uv.detach(), centroid, atol=0.05), (uv, centroid)
    uv.sum().backward()
    assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_camera_rotation_is_a_left_multiply_in_the_world_frame():
    mesh, cam, lights = _scene(16)
    w = torch.tensor([0.0, 0.05, 0.0], dtype=F64)
    R = torchigd.axis_angle_to_matrix(w).numpy() @ cam.rotation
    turned = torchigd.Camera(16, 16, cam.fx, cam.fy, cam.cx, cam.cy, R, cam.position)
    a = torchigd.render(mesh, cam, {"camera_rotation": w}, lights=lights, spp=2)
    b = torchigd.render(mesh, turned, {}, lights=lights, spp=2)
    assert torch.allclose(a.float(), b, atol=1e-6)


# ---- 2. torch.func and torch.compile --------------------------------------------------------------

def test_torch_func_grad_jacrev_jacfwd_agree_with_autograd():
    mesh, cam, lights = _scene(16)
    w = smooth_weight(16, 16)
    t0, r0 = torch.tensor([0.05, 0, 0], dtype=F64), torch.tensor([0, 0.2, 0], dtype=F64)

    def loss(t, r):
        return (torchigd.render(mesh, cam, {"translation": t, "rotation": r}, lights=lights, spp=4) * w).sum()

    t, r = t0.clone().requires_grad_(), r0.clone().requires_grad_()
    loss(t, r).backward()
    gt, gr = torch.func.grad(loss, argnums=(0, 1))(t0, r0)
    assert torch.allclose(gt, t.grad, rtol=1e-12) and torch.allclose(gr, r.grad, rtol=1e-12)

    def image(t):
        return torchigd.render(mesh, cam, {"translation": t, "rotation": r0}, lights=lights, spp=4)

    Jr, Jf = torch.func.jacrev(image)(t0), torch.func.jacfwd(image)(t0)
    assert Jr.shape == (16, 16, 3, 3)
    assert torch.allclose(Jr, Jf, atol=1e-10 * float(Jr.abs().max()))
    assert torch.allclose((Jr * w[..., None]).sum((0, 1, 2)), gt, rtol=1e-10)


def test_vmap_equals_the_batched_render():
    mesh, cam, lights = _scene(16)
    T = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0, -0.1, 0.2]], dtype=F64)
    f = lambda t: torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=2)  # noqa: E731
    assert torch.equal(torch.func.vmap(f)(T), torchigd.render(mesh, cam, {"translation": T[:, None]}, lights=lights,
                                                                 spp=2))
    g = torch.func.vmap(torch.func.grad(lambda t: f(t).sum()))(T)  # per-pose gradients
    for b in range(3):
        x = T[b].clone().requires_grad_()
        f(x).sum().backward()
        assert torch.allclose(g[b], x.grad, rtol=1e-12)


def test_torch_compile_fullgraph_equals_eager():
    mesh, cam, lights = _scene(16)
    w = smooth_weight(16, 16)

    def loss(t, bg):
        return (torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=4, background=bg) * w).sum()

    compiled = torch.compile(loss, fullgraph=True)
    for it in range(2):  # a second call reuses the graph
        t, bg = torch.tensor([0.05 * it, 0, 0], dtype=F64, requires_grad=True), torch.tensor(0.1, dtype=F64,
                                                                                              requires_grad=True)
        out = compiled(t, bg)
        out.backward()
        t2, bg2 = t.detach().clone().requires_grad_(), bg.detach().clone().requires_grad_()
        ref = loss(t2, bg2)
        ref.backward()
        assert float(out) == pytest.approx(float(ref), rel=1e-12)
        assert torch.allclose(t.grad, t2.grad, rtol=1e-12) and torch.allclose(bg.grad, bg2.grad, rtol=1e-12)


def test_shade_and_gradient_image_under_torch_func_and_compile():
    mesh, cam, lights = _scene(12)
    t0 = torch.tensor([0.02, 0, 0], dtype=F64)
    samples = torchigd.trace(mesh, cam, {"translation": t0}, lights=lights, spp=2)
    f = lambda t: torchigd.shade(samples, {"translation": t}).sum()  # noqa: E731
    t = t0.clone().requires_grad_()
    f(t).backward()
    assert torch.allclose(torch.func.grad(f)(t0), t.grad, rtol=1e-12)
    assert torch.allclose(torch.compile(f, fullgraph=True)(t0), f(t0), rtol=1e-12)
    d = torch.tensor([1.0, 0, 0], dtype=F64)
    gi = torchigd.gradient_image(mesh, cam, {"translation": t0}, direction=d, lights=lights, spp=2)
    J = torch.func.jacfwd(lambda t: torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=2))(t0)
    assert torch.allclose(gi, J[..., 0], atol=1e-12)
    # many directions at once: vmap over the direction
    dirs = torch.eye(3, dtype=F64)
    gis = torch.func.vmap(lambda d: torchigd.gradient_image(mesh, cam, {"translation": t0}, direction=d,
                                                           lights=lights, spp=2))(dirs)
    assert torch.allclose(gis.movedim(0, -1), J, atol=1e-12)


# ---- 3. no silent second derivatives ----------------------------------------------------------------

def test_batched_cotangents_work_through_torch_func_and_raise_clearly_through_is_grads_batched():
    """torch.func.vmap over torch.func.vjp batches cotangents (one backward, the kept hits shared): the
    same gradients as a loop. torch.autograd.grad's is_grads_batched (torch's legacy vmap) has no rule
    for the kernels: it raises a message that names the way that works."""
    mesh, cam, lights = _scene(12)
    t, w = torch.tensor([0.01, 0.02, 0.0], dtype=F64), torch.tensor([0.1, 0.0, 0.05], dtype=F64)

    def f(t, w):
        return torchigd.render(mesh, cam, {"translation": t, "rotation": w}, lights=lights, spp=4)

    img, vjp = torch.func.vjp(f, t, w)
    V = torch.randn((3,) + img.shape, dtype=F64, generator=torch.Generator().manual_seed(0))
    batched = torch.func.vmap(vjp)(V)
    tt, ww = t.clone().requires_grad_(), w.clone().requires_grad_()
    for k in range(3):
        for got, want in zip(batched, torch.autograd.grad(f(tt, ww), (tt, ww), V[k])):
            torch.testing.assert_close(got[k], want, rtol=1e-12, atol=1e-15)
    with pytest.raises(RuntimeError, match="is_grads_batched.*torch.func.vmap over torch.func.vjp"):
        torch.autograd.grad(f(tt, ww), (tt, ww), V, is_grads_batched=True)


def test_double_backward_and_hessians_raise():
    mesh, cam, lights = _scene(8)
    r = torch.tensor([0.1, 0.2, 0.0], dtype=F64, requires_grad=True)
    loss = torchigd.render(mesh, cam, {"rotation": r}, lights=lights, spp=2).sum()
    (g,) = torch.autograd.grad(loss, r, create_graph=True)
    with pytest.raises(RuntimeError, match="second-order"):
        g.sum().backward()
    f = lambda r: torchigd.render(mesh, cam, {"rotation": r}, lights=lights, spp=2).sum()  # noqa: E731
    for transform in (torch.func.hessian, lambda f: torch.func.jacrev(torch.func.jacrev(f)),
                      lambda f: torch.func.jacfwd(torch.func.jacfwd(f))):
        with pytest.raises(RuntimeError, match="second-order"):
            transform(f)(r.detach())


# ---- 4. no guessed batch, no dropped gradient or appearance ----------------------------------------------

@pytest.mark.parametrize("params, match", [
    ({"rotation": torch.eye(3)}, "matrix_to_axis_angle"),
    ({"translation": torch.zeros(4, 3)}, r"\(4, 1, 3\)"),
    ({"camera_rotation": torch.eye(3)}, "matrix_to_axis_angle"),
])
def test_ambiguous_shapes_are_refused_with_the_way_out(params, match):
    mesh, cam, lights = _scene(8)
    with pytest.raises(ValueError, match=match):
        torchigd.render(mesh, cam, params, lights=lights, spp=1)


def test_per_face_albedo_is_refused_and_points_to_face_colors():
    mesh, cam, lights = _scene(8)
    with pytest.raises(ValueError, match="face_colors"):
        torchigd.render(mesh, cam, {"albedo": torch.rand(len(mesh.faces), 3)}, lights=lights, spp=1)


def test_vertices_that_require_grad_are_refused():
    s = trimesh.creation.icosphere(1)
    with pytest.raises(ValueError, match="rigid"):
        torchigd.Mesh(torch.tensor(s.vertices, requires_grad=True), s.faces)


def test_background_gradient_is_exact():
    mesh, cam, lights = _scene(16)
    w = smooth_weight(16, 16)
    bg = torch.tensor([0.2, 0.1, 0.3], dtype=F64, requires_grad=True)
    (torchigd.render(mesh, cam, {}, lights=lights, spp=4, background=bg) * w).sum().backward()
    h = 1e-3
    for c in range(3):  # the image is linear in the background: central differences are exact
        e = torch.zeros(3, dtype=F64)
        e[c] = h
        fd = ((torchigd.render(mesh, cam, {}, lights=lights, spp=4, background=(bg + e).detach()).double()
               - torchigd.render(mesh, cam, {}, lights=lights, spp=4, background=(bg - e).detach()).double())
              * w).sum() / (2 * h)
        assert float(bg.grad[c]) == pytest.approx(float(fd), rel=1e-6)
    assert torchigd.explain(mesh, cam, {}, lights=lights, background=bg).differentiated == ["background"]


def test_trimesh_vertex_colours_and_textures_are_used():
    mesh, cam, lights = _scene(16)
    s = trimesh.creation.icosphere(3)
    s.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(s.vertices), 1))
    img = torchigd.render(s, cam, {}, lights=lights, spp=4)
    assert img[..., 0].sum() > 10 * img[..., 1].sum()


def test_a_differentiated_render_with_nothing_in_view_warns():
    mesh, cam, lights = _scene(8)
    away = torchigd.Camera.look_at((0, 0, 4), (0, 0, 8), fov=40, width=8, height=8)
    import torchigd.rendering as R

    R._warned.discard("nothing")
    with pytest.warns(UserWarning, match="no mesh is visible"):
        torchigd.render(mesh, away, {"translation": torch.zeros(3, requires_grad=True)}, lights=lights, spp=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torchigd.render(mesh, cam, {"translation": torch.zeros(3, requires_grad=True)}, lights=lights, spp=1)
    # a visible mesh with its light off is as dark as the background: the message says so too
    R._warned.discard("nothing")
    with pytest.warns(UserWarning, match="as dark as the background"):
        torchigd.render(mesh, cam, {"translation": torch.zeros(3, requires_grad=True), "light_intensity": torch.zeros(1)},
                        lights=lights, spp=1)


# ---- 5. pickling and trimesh conversion --------------------------------------------------------------

def test_meshes_pickle_deepcopy_and_torch_save():
    mesh, cam, lights = _scene(12)
    ref = torchigd.render(mesh, cam, {}, lights=lights, spp=2)
    mesh.bvh  # noqa: B018 (built: the copies must not try to pickle it)
    for other in (pickle.loads(pickle.dumps(mesh)), copy.deepcopy(mesh)):
        assert torch.equal(torchigd.render(other, cam, {}, lights=lights, spp=2), ref)
    model = torch.nn.Module()
    model.mesh = mesh
    buf = io.BytesIO()
    torch.save(model, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    assert torch.equal(torchigd.render(loaded.mesh, cam, {}, lights=lights, spp=2), ref)


def test_meshes_go_to_spawned_workers_and_dataloaders():
    mesh, cam, lights = _scene(12)
    with mp.get_context("spawn").Pool(1) as pool:
        got = pool.apply(workers.render_sum, (mesh, cam, lights))
    assert got == pytest.approx(float(torchigd.render(mesh, cam, {}, lights=lights, spp=2).sum()), rel=1e-12)
    loader = torch.utils.data.DataLoader(workers.RenderDataset(mesh, cam, lights), batch_size=2, num_workers=1,
                                         multiprocessing_context="spawn")
    (batch,) = list(loader)
    assert batch.shape == (2, 12, 12, 3)


def test_trimesh_conversion_is_cached_per_object():
    s = trimesh.creation.icosphere(4)
    from torchigd.scene import as_mesh

    first = as_mesh(s)
    assert as_mesh(s) is first  # no conversion on later calls
    s.vertices = s.vertices * 2.0
    assert as_mesh(s) is not first and np.allclose(as_mesh(s).vertices, s.vertices)


# ---- 6. rotations and the usual 6D pose ------------------------------------------------------------------

def test_rotation_helpers_round_trip_near_zero_and_pi():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    for angle in (0.0, 1e-10, 1e-5, 0.7, 2.5, math.pi - 1e-5, math.pi - 1e-10):
        w = torch.tensor(axes * angle, dtype=F64)
        R = torchigd.axis_angle_to_matrix(w)
        np.testing.assert_allclose(R.numpy(), Rotation.from_rotvec(w.numpy()).as_matrix(), atol=1e-12)
        back = torchigd.matrix_to_axis_angle(R)
        np.testing.assert_allclose(torchigd.axis_angle_to_matrix(back).numpy(), R.numpy(), atol=1e-9)
        if angle < 3:
            np.testing.assert_allclose(back.numpy(), w.numpy(), atol=1e-9)
    w = torch.zeros(2, 3, dtype=F64, requires_grad=True)
    torchigd.matrix_to_axis_angle(torchigd.axis_angle_to_matrix(w)).sum().backward()
    assert torch.isfinite(w.grad).all()


def test_pivot_at_the_origin_gives_R_x_plus_t():
    s = trimesh.creation.box(extents=(0.5, 0.3, 0.2))
    s.apply_translation([0.4, 0.1, -0.2])
    mesh = torchigd.Mesh(s.vertices, s.faces, pivot=(0, 0, 0))
    w, t = torch.tensor([0.3, -0.5, 0.2], dtype=F64), torch.tensor([0.1, -0.3, 0.25], dtype=F64)
    R = torchigd.axis_angle_to_matrix(w).numpy()
    moved = torchigd.Mesh(s.vertices @ R.T + t.numpy(), s.faces)
    o = np.random.default_rng(1).normal(size=(500, 3)) * 0.1 + [0, 0, 3]
    d = moved.vertices.mean(axis=0) - o + np.random.default_rng(2).normal(size=(500, 3)) * 0.05
    a = torchigd.intersect(mesh, o, d, {"rotation": w, "translation": t})
    b = torchigd.intersect(moved, o, d)
    assert torch.equal(a["mesh"] >= 0, b["mesh"] >= 0) and (a["mesh"] >= 0).sum() > 50
    hit = a["mesh"] >= 0
    assert torch.allclose(a["t"][hit], b["t"][hit], rtol=1e-9)
