"""Issue 17: the Python layer. Memory after the backward, immutable cameras
and meshes, EXR and PNG I/O, dtype rules, one decision for explain and
render, one signature style, intersect as torch."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

import torchigd
from torchigd import _op, io
from torchigd.finite_differences import F64


def _scene(size=16):
    s = trimesh.creation.icosphere(subdivisions=3)
    mesh = torchigd.Mesh(s.vertices, s.faces)
    cam = torchigd.Camera.look_at((0.3, 0.2, 4), (0, 0, 0), fov=40, width=size, height=size)
    return mesh, cam, [torchigd.PointLight((2, 3, 4), 30.0)]


# ---- 1. kept hits are freed by the backward, and bounded in total -------------------------------------

def test_the_backward_frees_the_kept_hits_and_pending_ones_stay_bounded(no_pending_hits):
    mesh, cam, lights = _scene(32)
    base = _op.cached_bytes()
    t = torch.zeros(3, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=64)
    assert _op.cached_bytes() > base
    img.sum().backward()
    assert _op.cached_bytes() == base  # the image is still alive, its hits are not
    first = t.grad.clone()
    t.grad = None
    img2 = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=64)
    img2.sum().backward(retain_graph=True)
    again = t.grad.clone()
    img2.sum().backward()  # a second backward re-traces: bit-identical
    assert torch.equal(first, again) and torch.equal(t.grad, 2 * again)
    kept = [torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=1024) for _ in range(6)]
    assert _op.cached_bytes() <= _op.SAMPLE_CACHE_MB * 2**20  # renders never differentiated: bounded in total
    sum(k.sum() for k in kept).backward()  # their backwards still work (re-traced where dropped)
    assert torch.isfinite(t.grad).all()


def test_keeping_images_and_losses_after_backward_does_not_grow_memory():
    code = """
import resource, torch, trimesh, torchigd
s = trimesh.creation.icosphere(subdivisions=4)
mesh = torchigd.Mesh(s.vertices, s.faces)
cam = torchigd.Camera.look_at((0, 0, 4), (0, 0, 0), fov=40, width=48, height=48)
lights = [torchigd.PointLight((2, 3, 4), 30.0)]
t = torch.zeros(3, requires_grad=True)
log = []
def rss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
for i in range(10):
    img = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=1024)
    loss = img.square().mean()
    loss.backward()
    log.append((img, loss))  # the usual logging pattern: outputs kept, hits freed
    if i == 1:
        start = rss()
print(rss() - start)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    growth = float(out.stdout.split()[-1])
    assert growth < 100, growth  # was 110 MB per iteration


# ---- 2. cameras and meshes cannot change behind the render's back --------------------------------------

def test_cameras_and_meshes_are_immutable_copies():
    mesh, cam, lights = _scene(8)
    with pytest.raises(ValueError, match="read-only"):
        cam.position += 1.0
    with pytest.raises(ValueError, match="read-only"):
        cam.rotation[0, 0] = 2.0
    with pytest.raises(ValueError, match="read-only"):
        mesh.vertices[0] = 0.0
    position = np.array([0.0, 0.0, 4.0])
    c = torchigd.Camera(8, 8, 10.0, 10.0, 4.0, 4.0, np.diag([1.0, -1.0, -1.0]), position)
    position[0] = 100.0  # the caller's array: the camera kept its own copy
    assert c.position[0] == 0.0
    assert "forward=" in repr(c) and "down=" in repr(c)



def test_kept_scene_constants_follow_the_objects_not_their_addresses():
    """The scene's stacked constants are kept per scene: cameras and lights made and dropped in a
    loop (their addresses reused) each render as themselves, as with nothing kept."""
    from torchigd import params

    mesh = _scene(8)[0]

    def scene(i):
        return (torchigd.Camera.look_at((0.3 * i, 0.2, 4), (0, 0, 0), fov=40, width=8, height=8),
                torchigd.PointLight((2, 3 - i, 4), 10.0 + 5 * i))
    expected = []
    for i in range(4):
        params._constants_kept.clear()
        cam, light = scene(i)
        expected.append(torchigd.render(mesh, cam, {}, lights=light, spp=1))
    for i in range(4):
        cam, light = scene(i)
        assert torch.equal(torchigd.render(mesh, cam, {}, lights=light, spp=1), expected[i]), i
        del cam, light
    assert not torch.equal(expected[0], expected[1])


def test_moving_a_camera_between_forward_and_backward_is_impossible():
    mesh, cam, lights = _scene(16)
    t = torch.zeros(3, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=4)
    with pytest.raises(ValueError):
        cam.position[0] += 0.5
    img.sum().backward()
    t2 = torch.zeros(3, requires_grad=True)
    torchigd.render(mesh, cam, {"translation": t2}, lights=lights, spp=4).sum().backward()
    assert torch.equal(t.grad, t2.grad)


# ---- 3. EXR and PNG ------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(5, 7), (5, 7, 1), (5, 7, 3), (5, 7, 4)])
def test_exr_round_trips_every_shape_bit_exact(tmp_path, shape):
    a = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    io.write_exr(tmp_path / "a.exr", a)
    b = io.read_exr(tmp_path / "a.exr")
    assert tuple(b.shape) == shape and np.array_equal(b.numpy(), a)


def test_exr_reads_separate_rgba_channels(tmp_path):
    import OpenEXR

    a = np.random.default_rng(1).random((4, 6, 4)).astype(np.float32)
    channels = {c: np.ascontiguousarray(a[..., i]) for i, c in enumerate("RGBA")}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels) as f:
        f.write(str(tmp_path / "rgba.exr"))
    assert np.array_equal(io.read_exr(tmp_path / "rgba.exr").numpy(), a)


def test_image_io_errors_name_the_argument(tmp_path):
    io.write_png(tmp_path / "x.png", np.zeros((4, 4, 3)))
    for bad in (tmp_path / "x.png", tmp_path, tmp_path / "missing.exr"):
        with pytest.raises(ValueError, match="path"):
            io.read_exr(bad)
    with pytest.raises(ValueError, match="empty"):
        io.write_exr(tmp_path / "e.exr", np.zeros((0, 4, 3)))
    for v in (np.nan, np.inf):
        with pytest.raises(ValueError, match="image.*NaN or Inf"):
            io.write_png(tmp_path / "n.png", np.full((2, 2, 3), v))
    for e in (-1.0, float("nan"), 0.0):
        with pytest.raises(ValueError, match="exposure"):
            io.write_png(tmp_path / "e.png", np.zeros((2, 2, 3)), exposure=e)
    with pytest.raises(ValueError, match="values.*NaN"):
        io.signed_colormap(np.array([[0.0, np.nan]]))


# ---- 4. dtype rules ------------------------------------------------------------------------------------

def test_the_image_dtype_is_the_promotion_of_every_param():
    mesh, cam, lights = _scene(8)
    f32, f64 = torch.zeros(3), torch.ones(3, dtype=F64)
    for p in ({"translation": f32, "albedo": f64}, {"albedo": f64, "translation": f32}):
        assert torchigd.render(mesh, cam, p, lights=lights, spp=1).dtype == torch.float64
    assert torchigd.render(mesh, cam, {"translation": [0.0, 0.0, 0.0]}, lights=lights, spp=1).dtype == \
        torch.get_default_dtype()
    assert torchigd.render(mesh, cam, {"translation": torch.zeros(3, dtype=torch.int64)}, lights=lights,
                           spp=1).dtype == torch.get_default_dtype()
    half = torchigd.render(mesh, cam, {"translation": torch.zeros(3, dtype=torch.float16)}, lights=lights, spp=1)
    assert half.dtype == torch.float16


def test_a_half_gradient_that_would_overflow_raises():
    mesh, cam, lights = _scene(8)
    t = torch.zeros(3, dtype=torch.float16, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=1)
    with pytest.raises(ValueError, match=r"params\['translation'\].*float16"):
        (img.float() * 3e4).sum().backward()  # grad_output fits float16, the pose gradient does not


def test_bfloat16_params_render_and_differentiate():
    # numpy has no bfloat16: the checks on the returned image must not hand it one (a fuzz finding)
    mesh, cam, lights = _scene(8)
    t = torch.zeros(3, dtype=torch.bfloat16, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=1)
    assert img.dtype == torch.bfloat16
    img.float().sum().backward()
    assert t.grad.dtype == torch.bfloat16 and bool(torch.isfinite(t.grad).all()) and bool(t.grad.abs().sum() > 0)
    torchigd.rendering._warned.discard("nothing")
    away = torchigd.Camera.look_at((0, 0, 4), (0, 0, 8), fov=40, width=8, height=8)
    with pytest.warns(UserWarning, match="no mesh is visible"):  # 0.1 is not a bfloat16: compared as one
        torchigd.render(mesh, away, {"translation": t}, lights=lights, spp=1, background=0.1)


@pytest.mark.parametrize("outputs", [None, ("mask",), ("rgb", "depth")])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_the_kernels_image_summary_is_what_numpy_finds(outputs, dtype):
    """render_image says whether every pixel is the background (the nothing-visible warning reads it):
    the rgb channels against the background rounded to the image's dtype, or all zero without rgb."""
    mesh, cam, lights = _scene(8)
    away = torchigd.Camera.look_at((0, 0, 4), (0, 0, 8), fov=40, width=8, height=8)
    seen = set()
    for c in (cam, away):
        for bg in (0.0, 0.1):
            t = torch.zeros(3, dtype=dtype, requires_grad=True)
            out = torchigd.render(mesh, c, {"translation": t}, lights=lights, spp=1, background=bg, outputs=outputs)
            first = out if outputs is None else out[outputs[0]]  # a view at the kernel image's start
            flag = _op.background_only(first)
            if outputs is None or "rgb" in outputs:
                rgb = (out if outputs is None else out["rgb"]).detach().numpy()
                expected = bool((rgb == np.asarray(bg, dtype=rgb.dtype)).all())
            else:
                expected = not out["mask"].detach().numpy().any()
            assert flag is expected
            seen.add(flag)
    assert seen == {True, False}
    t16 = torch.zeros(3, dtype=torch.float16, requires_grad=True)  # rounded after the kernel: checked in Python
    assert _op.background_only(torchigd.render(mesh, cam, {"translation": t16}, lights=lights, spp=1)) is None


def test_renders_without_params_keep_their_constants_per_scene_background_and_dtype():
    from torchigd import params as P

    mesh, cam, lights = _scene(8)
    ms, ls = torchigd.scene.as_mesh_list(mesh), torchigd.scene.as_light_list(lights)
    r = P.resolve({}, ms, ls, [cam])
    assert r.constant and P.resolve(None, ms, ls, [cam]) is r and P.resolve({}, ms, ls, [cam], 0.5) is not r
    assert not P.resolve({"translation": torch.zeros(3)}, ms, ls, [cam]).constant
    a, b = (torchigd.render(mesh, cam, {}, lights=lights, spp=2) for _ in range(2))
    assert torch.equal(a, b)
    c = torchigd.render(mesh, cam, {}, lights=lights, spp=2, background=0.5)
    empty = a == 0  # pixels no sample of which hit the sphere: the other background there
    assert empty.any() and float((c[empty] - 0.5).abs().max()) < 0.01  # (a few see an unlit part too)
    with pytest.raises(ValueError, match="background"):
        torchigd.render(mesh, cam, {}, lights=lights, spp=2, background=float("nan"))
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        d = torchigd.render(mesh, cam, {}, lights=lights, spp=2)
    finally:
        torch.set_default_dtype(old)
    assert d.dtype == F64 and torch.allclose(d.float(), a, rtol=1e-6, atol=1e-6)
    assert torch.equal(torchigd.render(mesh, cam, {"translation": torch.zeros(3)}, lights=lights, spp=2), a)


def test_a_param_changed_in_place_before_the_backward_raises():
    # the backward reuses the forward's arrays, which view the params: torch's check of the saved
    # tensors must still see an in-place change (a float64 (1, 3) translation is saved as a view of it)
    mesh, cam, lights = _scene(8)
    t = torch.zeros(1, 3, dtype=F64, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=1)
    with torch.no_grad():
        t += 0.1
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        img.sum().backward()



def test_a_render_loop_reuses_only_torchigds_own_constants_and_checks_every_user_value():
    """From the second call of a loop on, a kernel call converts and checks only the inputs that are
    not the scene's own unchanged constants (_op._Call.with_inputs). A user's tensor is checked on
    every call: it can change without a version bump (through .data), and NaN must still raise."""
    mesh, cam, lights = _scene(8)
    checked = []
    check = _op._Call._check

    def spy(self, keys=_op.TENSORS):
        checked.append(tuple(keys))
        return check(self, keys)

    t = torch.zeros(3, requires_grad=True)
    albedo = torch.full((1, 1, 3), 0.5, dtype=F64)  # already the kernels' layout: passed on as this tensor
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_op._Call, "_check", spy)
        for _ in range(3):
            torchigd.render(mesh, cam, {"translation": t, "albedo": albedo}, lights=lights, spp=1)
    # the rotation is the scene's own (no params["rotation"]): checked once; the user's values every call
    assert checked[0] == _op.TENSORS and checked[1] == checked[2] == ("t", "albedo"), checked
    image = torchigd.render(mesh, cam, {"translation": t, "albedo": albedo}, lights=lights, spp=1)
    albedo.data[0, 0, 1] = float("nan")  # no version bump
    with pytest.raises(ValueError, match="albedo"):
        torchigd.render(mesh, cam, {"translation": t, "albedo": albedo}, lights=lights, spp=1)
    with pytest.raises(ValueError, match="translation"):
        torchigd.render(mesh, cam, {"translation": t.detach() + float("inf")}, lights=lights, spp=1)
    albedo.data[0, 0, 1] = 0.5
    assert torch.equal(torchigd.render(mesh, cam, {"translation": t, "albedo": albedo}, lights=lights, spp=1), image)


def test_a_meshs_kept_look_follows_its_arrays():
    """A mesh keeps the kernels' Look of its own arrays from call to call; a texture assigned since
    renders as a mesh made with it does."""
    quad_v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    quad_f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    red, blue = np.zeros((4, 4, 3)), np.zeros((4, 4, 3))
    red[..., 0], blue[..., 2] = 0.8, 0.6
    cam = torchigd.Camera.look_at((0, 0, 3), (0, 0, 0), fov=40, width=8, height=8)
    lights = [torchigd.PointLight((0, 0, 3), 20.0)]
    mesh = torchigd.Mesh(quad_v, quad_f, uv=uv, texture=red)
    t = torch.zeros(3, requires_grad=True)
    first = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=2)
    assert torch.equal(torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=2), first)
    mesh.texture = blue
    changed = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=2)
    expected = torchigd.render(torchigd.Mesh(quad_v, quad_f, uv=uv, texture=blue), cam, {"translation": t},
                               lights=lights, spp=2)
    assert torch.equal(changed, expected) and not torch.equal(changed, first)

# ---- 5. explain and render decide the same way ---------------------------------------------------------------

def test_explain_reports_what_render_computes(monkeypatch):
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
    import scenes

    sc = scenes.bunny_wall(24)
    assert torchigd.explain(sc.meshes, sc.cam, {"translation": torch.zeros(2, 3)}, lights=sc.lights).terms == \
        ["interior"]  # nothing requires grad: nothing moves, as in render
    import torchigd.terms as terms

    seen = []
    real = terms.choose_for_call
    monkeypatch.setattr(terms, "choose_for_call", lambda call: seen.append(real(call)) or seen[-1])
    for p in ({"translation": torch.zeros(2, 3, requires_grad=True)}, {"camera_rotation": torch.zeros(3, requires_grad=True)},
              {"albedo": torch.ones(2, 3, requires_grad=True)}):
        explained = torchigd.explain(sc.meshes, sc.cam, p, lights=sc.lights)
        seen.clear()
        torchigd.render(sc.meshes, sc.cam, p, lights=sc.lights, spp=2).sum().backward()
        assert [c.names for c in seen] == [explained.terms] and seen[0].reasons == explained.reasons


def test_a_lone_meshs_kept_choice_is_the_one_choose_makes(bunny, sphere, monkeypatch):
    """A lone mesh's boundary-term choice is kept per config and differentiated inputs (no position
    enters it: _op._boundary_choice); every backward's must equal a fresh choice, whatever moved."""
    import torchigd.terms as terms
    from conftest import bunny_view

    monkeypatch.setattr(_op, "_lone_choices", {})
    seen = []
    real = _op._boundary_choice
    monkeypatch.setattr(_op, "_boundary_choice", lambda call: seen.append((call, real(call))) or seen[-1][1])
    for mesh in (bunny, sphere):  # concave, convex
        cam, lights = bunny_view(mesh, 16)
        lo, hi = mesh.bounds()
        size = float(np.linalg.norm(hi - lo))
        for wrt in ("translation", "rotation", "light_position", "camera_translation"):
            for step in (0.0, 0.05, -0.1):  # the same config at other poses, lights and cameras
                value = torch.tensor(cam.position if wrt == "camera_translation" else
                                     lights[0].position if wrt == "light_position" else [0.0, 0.0, 0.0]) + step * size
                for outputs in (None, ("mask",)):
                    out = torchigd.render(mesh, cam, {wrt: value.requires_grad_()}, lights=lights, spp=2,
                                          outputs=outputs)
                    (out if outputs is None else out["mask"]).sum().backward()
    assert len(seen) == 2 * 4 * 3 * 2 and len(_op._lone_choices) == 2 * 4 * 2  # kept, and asked again
    for call, kept in seen:
        assert kept == _op._choice_key(terms.choose_for_call(call))
    assert len({kept for _, kept in seen}) >= 4  # what moves and what is rendered change the choice


# ---- 6. one signature style, intersect as torch, seeds, names ----------------------------------------------

def test_options_are_keyword_only_everywhere():
    mesh, cam, lights = _scene(8)
    for fn in (torchigd.render, torchigd.explain, torchigd.trace):
        with pytest.raises(TypeError):
            fn(mesh, cam, {}, lights)
    with pytest.raises(TypeError, match="direction"):
        torchigd.gradient_image(mesh, cam, {"translation": torch.zeros(3)}, "translation")
    e = torchigd.explain(mesh, cam, {}, lights=lights, threads=1, spp=2, outputs=("rgb", "mask"))
    assert e.outputs == ("rgb", "mask")


def test_intersect_returns_exact_differentiable_torch_tensors():
    q = torchigd.Mesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    t = torch.tensor([0.0, 0.0, -0.6], dtype=F64, requires_grad=True)
    hits = torchigd.intersect(q, [[0.1, 0.2, 4.0]], [[0.0, 0.0, -1.0]], {"translation": t})
    assert all(isinstance(v, torch.Tensor) for v in hits.values())
    assert float(hits["t"][0]) == pytest.approx(4.6, abs=1e-12)  # exact in float64, not 4.5999999
    hits["t"].sum().backward()
    assert torch.allclose(t.grad, torch.tensor([0.0, 0.0, -1.0], dtype=F64))
    assert torch.allclose(hits["point"][0].detach(), torch.tensor([0.1, 0.2, -0.6], dtype=F64))
    with pytest.raises(ValueError, match="camera_translation"):
        torchigd.intersect(q, [[0, 0, 4.0]], [[0, 0, -1.0]], {"camera_translation": torch.zeros(3)})


def test_seeds_cover_64_bits_and_refuse_more():
    mesh, cam, lights = _scene(8)
    top = torchigd.render(mesh, cam, {}, lights=lights, spp=1, seed=2**64 - 1)
    assert not torch.equal(top, torchigd.render(mesh, cam, {}, lights=lights, spp=1, seed=0))
    assert torch.equal(top, torchigd.render(mesh, cam, {}, lights=lights, spp=1, seed=2**64 - 1))
    for bad in (2**64, -1, 1.5, True):
        with pytest.raises(ValueError, match="seed"):
            torchigd.render(mesh, cam, {}, lights=lights, spp=1, seed=bad)


def test_value_errors_name_the_users_key():
    mesh, cam, lights = _scene(8)
    with pytest.raises(ValueError, match=r"params\['light_position'\]"):
        torchigd.render(mesh, cam, {"light_position": torch.tensor([1e20, 0, 0])}, lights=lights, spp=1)
    with pytest.raises(ValueError, match=r"params\['camera_rotation'\]"):
        torchigd.render(mesh, cam, {"camera_rotation": torch.tensor([np.nan, 0, 0])}, lights=lights, spp=1)


def test_shade_runs_on_all_threads_with_the_same_result():
    mesh, cam, lights = _scene(24)
    p = {"translation": torch.tensor([0.05, 0, 0], dtype=F64)}
    one = torchigd.trace(mesh, cam, p, lights=lights, spp=8, threads=1)
    two = torchigd.trace(mesh, cam, p, lights=lights, spp=8, threads=2)
    moved = {"translation": torch.tensor([0.07, 0.01, 0], dtype=F64)}
    assert torch.equal(torchigd.shade(one, moved), torchigd.shade(two, moved))


def test_a_static_row_of_the_translation_tensor_costs_no_backward_work_and_changes_no_gradient():
    """Issue 15 item 3: a wall passed in the same (M, 3) tensor without grad is marked static (its
    samples skip the backward), and the moving mesh's gradient is the one computed with every row live."""
    from conftest import smooth_weight
    from torchigd.params import resolve

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
    import scenes

    sc = scenes.bunny_wall(24)
    live = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    (torchigd.render(sc.meshes, sc.cam, {"translation": live}, lights=sc.lights, spp=4) * smooth_weight(24, 24)
     ).sum().backward()
    bunny = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    stacked = torch.stack([bunny, torch.zeros(3, dtype=torch.float64)])
    assert resolve({"translation": stacked}, sc.meshes, sc.lights, [sc.cam]).mesh_grad == (True, False)
    (torchigd.render(sc.meshes, sc.cam, {"translation": stacked}, lights=sc.lights, spp=4) * smooth_weight(24, 24)
     ).sum().backward()
    assert torch.equal(bunny.grad, live.grad[0])
    assert live.grad[1].abs().sum() > 0  # the wall's row was live in the first call


def test_trace_takes_terms_like_render_and_refuses_boundary_terms():
    s = trimesh.creation.icosphere(subdivisions=1)
    cam = torchigd.Camera.look_at((0, 0, 4), (0, 0, 0), fov=30, width=8, height=8)
    samples = torchigd.trace(s, cam, {}, spp=1, terms="interior")
    assert torchigd.shade(samples, {}).shape == (8, 8, 3)
    with pytest.raises(ValueError, match="terms: trace/shade evaluate the interior estimator"):
        torchigd.trace(s, cam, {}, spp=1, terms="auto")
