"""Issue 12: real objects. UV textures (bilinear, nearest), vertex and face
colours, smooth normals, ambient and directional lights: forward references,
exact estimator derivatives (gradcheck), true derivatives (finite
differences), loading from files, bad input."""
import os
import sys

import numpy as np
import pytest
import torch
import trimesh
from torch.autograd import gradcheck

import torchigd
from conftest import smooth_weight
from torchigd.finite_differences import F64, agree, rel_l1, scalar_fd, scalar_grad

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
import scenes  # noqa: E402

DATA = os.path.join(os.path.dirname(__file__), "..", "examples", "data")


def checker(n=8, colors=((0.9, 0.8, 0.2), (0.1, 0.3, 0.8))):
    tex = np.empty((n, n, 3))
    i, j = np.mgrid[0:n, 0:n]
    tex[(i + j) % 2 == 0] = colors[0]
    tex[(i + j) % 2 == 1] = colors[1]
    return tex


def textured_sphere(filter="bilinear", smooth=True, radius=0.6, subdivisions=4, n=8):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = s.vertices / radius
    uv = np.stack([np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi) + 0.5, np.arcsin(np.clip(v[:, 1], -1, 1)) / np.pi + 0.5], 1)
    # per corner, so that the seam at u = 0 | 1 does not smear the texture across the sphere
    corner = uv[s.faces]
    wrap = corner[..., 0].max(1) - corner[..., 0].min(1) > 0.5
    corner[wrap] = np.where(corner[wrap][..., :1] < 0.5, corner[wrap] + [1, 0], corner[wrap])
    return torchigd.Mesh(s.vertices, s.faces, uv=corner, texture=checker(n), texture_filter=filter, smooth=smooth)


def textured_plane(filter="nearest", half=0.6, z=0.0, n=6):
    q = scenes.quad((0, 0, z), (half, 0, 0), (0, half, 0))
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]) * 1.5
    return torchigd.Mesh(q.vertices, q.faces, uv=uv, texture=checker(n), texture_filter=filter)


CAM = dict(eye=(0.4, 0.3, 2.4), target=(0, 0, 0), fov=40)


def _cam(size):
    return torchigd.Camera.look_at(width=size, height=size, **CAM)


LIGHTS = [torchigd.AmbientLight(0.2), torchigd.DirectionalLight((-0.3, -0.6, -1.0), 1.5),
          torchigd.PointLight((1.0, 1.5, 2.0), 3.0)]


# ---- forward: against an independent reference ---------------------------------------------------------

def _bilinear(tex, u, v):
    """GL_LINEAR with GL_REPEAT, written out independently of the C++ one."""
    H, W = tex.shape[:2]
    x, y = u * W - 0.5, (1 - v) * H - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    t = lambda i, j: tex[i % H, j % W]  # noqa: E731
    return (t(y0, x0) * (1 - fx) * (1 - fy) + t(y0, x0 + 1) * fx * (1 - fy) + t(y0 + 1, x0) * (1 - fx) * fy
            + t(y0 + 1, x0 + 1) * fx * fy)


def _reference(mesh, cam, rays_per_px, seed):
    """Pixel averages of albedo * texture (ambient light 1) from trimesh/embreex ray hits."""
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    rng = np.random.default_rng(seed)
    H, W = cam.height, cam.width
    rows, cols = np.mgrid[0:H, 0:W]
    img = np.zeros((H, W, 3))
    for _ in range(rays_per_px):
        u = cols + rng.random((H, W))
        v = rows + rng.random((H, W))
        d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1).reshape(-1, 3) @ cam.rotation.T
        o = np.tile(cam.position, (len(d), 1))
        tri, ray, loc = tm.ray.intersects_id(o, d, multiple_hits=False, return_locations=True)
        bary = trimesh.triangles.points_to_barycentric(tm.triangles[tri], loc)
        uv = np.einsum("ij,ijk->ik", bary, mesh.corner_uv[tri].astype(np.float64))
        flat = img.reshape(-1, 3)
        flat[ray] += _bilinear(mesh.texture, uv[:, 0], uv[:, 1])
    return img / rays_per_px


def test_textured_sphere_matches_an_independent_reference():
    mesh = textured_sphere(smooth=False)
    cam = _cam(48)
    ours = [torchigd.render(mesh, cam, {}, lights=[torchigd.AmbientLight(1.0)], spp=256, filter="box", seed=s).double()
            .numpy() for s in (0, 1)]
    ref = [_reference(mesh, cam, 64, s) for s in (0, 1)]
    noise = np.sqrt((rel_l1(ours[0], ours[1]) ** 2 + rel_l1(ref[0], ref[1]) ** 2) / 2)
    err = rel_l1(ours[0], ref[0])
    print(f"textured sphere vs trimesh rays + own bilinear: relative L1 {err:.4f}, noise level {noise:.4f}")
    assert err < 1.5 * noise + 2e-3


@pytest.mark.parametrize("filter", ["bilinear", "nearest"])
def test_a_meshs_own_texture_in_float32_shades_like_the_same_texture_in_float64(filter):
    """The kernels read a mesh's own texture as float32 (half the memory traffic) and params' textures
    as float64: the same texels give the same image up to float32 rounding of the texels."""
    rng = np.random.default_rng(3)
    mesh = textured_sphere(filter=filter)
    mesh.texture = rng.uniform(0.05, 1.0, size=(13, 9, 3))  # not a checker: every texel and channel differs
    cam = _cam(32)
    lights = [torchigd.PointLight((1.0, 2.0, 3.0), 15.0)]
    own = torchigd.render(mesh, cam, {"translation": torch.zeros(3, dtype=F64)}, lights=lights, spp=8)
    given = torchigd.render(mesh, cam, {"translation": torch.zeros(3, dtype=F64),
                                        "texture": torch.tensor(mesh.texture)}, lights=lights, spp=8)
    assert own.dtype == given.dtype == F64 and own.max() > 0.1
    np.testing.assert_allclose(own.numpy(), given.numpy(), rtol=1e-6, atol=1e-7 * float(own.max()))
    assert not torch.equal(own, given)  # the float32 path was taken (a checker's texels would round exactly)


def test_ambient_and_directional_lights_have_their_closed_forms():
    q = torchigd.Mesh([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], [[0, 1, 2], [0, 2, 3]], albedo=(0.5, 0.4, 0.3))
    cam = torchigd.Camera.look_at((0, 0, 3), (0, 0, 0), fov=30, width=16, height=16)
    amb = torchigd.render(q, cam, {}, lights=[torchigd.AmbientLight((0.7, 0.2, 1.0))], spp=4, filter="box").double()
    np.testing.assert_allclose(amb[8, 8].numpy(), [0.35, 0.08, 0.3], rtol=1e-6)  # float32 image
    d = np.array([0.3, -0.2, -1.0])
    sun = torchigd.render(q, cam, {}, lights=[torchigd.DirectionalLight(d, 2.0)], spp=4, filter="box").double()
    cos = -np.dot([0, 0, 1.0], d / np.linalg.norm(d))
    np.testing.assert_allclose(sun[8, 8].numpy(), np.array([0.5, 0.4, 0.3]) / np.pi * 2.0 * cos, rtol=1e-6)


def test_directional_lights_cast_shadows():
    floor = torchigd.Mesh([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], [[0, 1, 2], [0, 2, 3]])
    card = torchigd.Mesh([[-0.3, -0.3, 1], [0.3, -0.3, 1], [0.3, 0.3, 1], [-0.3, 0.3, 1.0]], [[0, 1, 2], [0, 2, 3]])
    cam = torchigd.Camera.look_at((0, -3, 4), (0, 0, 0), fov=40, width=32, height=32)
    sun = torchigd.DirectionalLight((0, 0, -1), 2.0)
    lit = torchigd.render([floor], cam, {}, lights=[sun], spp=4, outputs=("rgb", "mesh_id"))
    both = torchigd.render([floor, card], cam, {}, lights=[sun], spp=4, outputs=("rgb", "mesh_id"))
    (uv,), _ = cam.project(np.array([[0.0, 0.0, 0.0]]))  # under the card, straight down: its shadow
    col, row = int(uv[0]), int(uv[1])
    assert int(both["mesh_id"][row, col]) == 0  # the floor is seen there, past the card
    assert float(both["rgb"][row, col, 0]) < 0.05 * float(lit["rgb"][row, col, 0])


def _sphere_truth(cam, centre, radius, direction, albedo=0.8, irradiance=2.0):
    """Analytic pixel-centre radiance of a sphere under a directional light (and the hit mask)."""
    o, d = cam.rays()
    o, d = o.numpy(), d.numpy()
    oc = o - centre
    b = (d * oc).sum(-1)
    disc = b * b - (oc * oc).sum(-1) + radius * radius
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0))
    n = (o + t[..., None] * d - centre) / radius
    w = np.asarray(direction, float) / np.linalg.norm(direction)
    return np.where(hit, albedo / np.pi * irradiance * np.maximum(0, -(n @ w)), 0.0), hit


def test_smooth_normals_shade_like_the_sphere_and_leave_no_terminator_speckles():
    direction = (-1.0, -0.2, 0.3)  # the terminator crosses the visible half
    cam = torchigd.Camera.look_at((0, 0, 3), (0, 0, 0), fov=40, width=64, height=64)
    truth, hit = _sphere_truth(cam, np.zeros(3), 1.0, direction)
    s = trimesh.creation.icosphere(subdivisions=3)  # coarse: 1280 faces
    err = {}
    for smooth in (True, False):
        mesh = torchigd.Mesh(s.vertices, s.faces, smooth=smooth)
        img = torchigd.render(mesh, cam, {}, lights=[torchigd.DirectionalLight(direction, 2.0)], spp=16,
                              filter="box", outputs=("rgb", "mask"))
        inside = (img["mask"].numpy() > 0.999) & hit
        ours = img["rgb"][..., 0].double().numpy()
        err[smooth] = np.abs(ours - truth)[inside].mean() / truth[inside].mean()
        if smooth:
            lit = inside & (truth > 0.1 * truth.max())
            speckles = lit & (ours < 0.5 * truth)
            assert speckles.sum() == 0, f"{speckles.sum()} dark pixels where the smooth sphere is lit"
    print(f"coarse icosphere vs the sphere: relative error smooth {err[True]:.3f}, flat {err[False]:.3f}")
    assert err[True] < 0.05 and err[True] < 0.5 * err[False]


def test_vertex_and_face_colours():
    s = trimesh.creation.icosphere(subdivisions=2)
    cam = torchigd.Camera.look_at((0, 0, 3), (0, 0, 0), fov=40, width=16, height=16)
    ambient = [torchigd.AmbientLight(1.0)]
    red = torchigd.Mesh(s.vertices, s.faces, vertex_colors=np.tile([0.9, 0.1, 0.0], (len(s.vertices), 1)))
    np.testing.assert_allclose(torchigd.render(red, cam, {}, lights=ambient, spp=4, filter="box")[8, 8].numpy(),
                               [0.9, 0.1, 0.0], rtol=1e-6)
    green = torchigd.Mesh(s.vertices, s.faces, face_colors=np.tile([0.1, 0.7, 0.2], (len(s.faces), 1)), albedo=0.5)
    np.testing.assert_allclose(torchigd.render(green, cam, {}, lights=ambient, spp=4, filter="box")[8, 8].numpy(),
                               [0.05, 0.35, 0.1], rtol=1e-6)  # albedo x face colour


# ---- exact derivatives of the estimator ---------------------------------------------------------------

def _gradcheck(mesh, cam, lights, params, key, outputs=None):
    samples = torchigd.trace(mesh, cam, params, lights=lights, spp=2, seed=5)
    value = params[key].detach().clone().to(F64).requires_grad_(True)

    def f(x):
        return torchigd.shade(samples, {**params, key: x})

    f(value).sum().backward()
    assert value.grad.abs().sum() > 0, f"the image does not depend on params[{key!r}]"
    assert gradcheck(f, (value.detach().clone().requires_grad_(True),), check_forward_ad=True)


@pytest.mark.parametrize("key", ["texture", "translation", "rotation", "light_direction", "light_intensity",
                                 "camera_focal", "camera_principal"])
def test_gradcheck_on_a_textured_smooth_sphere(key):
    mesh = textured_sphere(smooth=True, subdivisions=2, n=4)
    cam = _cam(10)
    params = {"translation": torch.tensor([0.02, 0.0, 0.0], dtype=F64), "rotation": torch.tensor([0, 0.2, 0.0], dtype=F64),
              "texture": torch.tensor(mesh.texture, dtype=F64), "light_direction": torch.tensor([-0.3, -0.6, -1.0], dtype=F64),
              "light_intensity": torch.tensor([0.2, 1.5, 3.0], dtype=F64),
              "camera_focal": torch.tensor([cam.fx, cam.fy], dtype=F64),
              "camera_principal": torch.tensor([cam.cx, cam.cy], dtype=F64)}
    _gradcheck(mesh, cam, LIGHTS, params, key)


def test_gradcheck_vertex_colours():
    s = trimesh.creation.icosphere(subdivisions=1)
    mesh = torchigd.Mesh(s.vertices, s.faces, vertex_colors=np.random.default_rng(0).random((len(s.vertices), 3)))
    _gradcheck(mesh, _cam(8), LIGHTS, {"vertex_colors": torch.tensor(mesh.vertex_colors)}, "vertex_colors")


def test_texel_gradients_equal_finite_differences():
    """The image is linear in the texels: central differences with the same samples are exact."""
    mesh = textured_sphere(n=4)
    cam = _cam(24)
    w = smooth_weight(24, 24)
    tex = torch.tensor(mesh.texture, dtype=F64, requires_grad=True)
    (torchigd.render(mesh, cam, {"texture": tex}, lights=LIGHTS, spp=4) * w).sum().backward()
    for (i, j, c) in [(0, 0, 0), (1, 2, 1), (3, 3, 2), (2, 1, 0)]:
        e = torch.zeros_like(tex)
        e[i, j, c] = 1e-3
        fd = sum(s * (torchigd.render(mesh, cam, {"texture": (tex + s * e).detach()}, lights=LIGHTS, spp=4)
                      .double() * w).sum() for s in (1, -1)) / 2e-3
        assert float(tex.grad[i, j, c]) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)


# ---- true derivatives: finite differences of independent renders ----------------------------------------

FD_CASES = {
    # name: (meshes, params key, direction, step in params units)
    "sphere, bilinear, translation x": (lambda: [textured_sphere("bilinear")], "translation", [1.0, 0, 0]),
    "sphere, nearest, rotation y": (lambda: [textured_sphere("nearest")], "rotation", [0, 1.0, 0]),
    "sphere, bilinear, camera x": (lambda: [textured_sphere("bilinear")], "camera_translation", [1.0, 0, 0]),
    "plane, nearest, translation y": (lambda: [textured_plane("nearest")], "translation", [0, 1.0, 0]),
    "plane, bilinear, rotation z": (lambda: [textured_plane("bilinear")], "rotation", [0, 0, 1.0]),
    "plane, nearest, camera rotation": (lambda: [textured_plane("nearest")], "camera_rotation", [0, 0.3, 1.0]),
}


@pytest.mark.parametrize("name", list(FD_CASES))
def test_textured_pose_gradients_match_finite_differences(name):
    make, key, direction = FD_CASES[name]
    meshes = make()
    size = 48
    cam = _cam(size)
    d = torch.tensor(direction, dtype=F64)
    # nearest-texel edges give the image curvature at the pixel scale: half-pixel steps bias the
    # reference (by 30% on the wall below), eighth-pixel steps do not
    px = 0.125 if "nearest" in name else 0.5
    step = px * 2.4 / cam.fx / (0.6 if "rotation" in key else 1.0)
    w = smooth_weight(size, size, seed=2)
    if name.startswith("sphere") and "rotation" in key:
        # a turning sphere only moves its texture: weigh the pixels by the texture seen at another pose
        w = torchigd.render(meshes, cam, {key: 0.15 * d}, lights=LIGHTS, spp=64).double() - 0.3
    grads = scalar_grad(meshes, cam, LIGHTS, key, d, w, spp=16, seeds=range(4))
    fds = scalar_fd(meshes, cam, LIGHTS, key, d, step, w, spp=64 if px == 0.5 else 256, seeds=range(100, 104))
    ok, diff, se = agree(grads, fds)
    print(f"{name}: {grads.mean():.3f} vs FD {fds.mean():.3f} (error {diff / abs(fds.mean()):.1%}, "
          f"s.e. {se:.3f})")
    assert ok, (grads, fds, diff, se)


def test_textured_sphere_before_a_textured_wall_matches_finite_differences():
    wall = textured_plane("nearest", half=2.0, z=-0.7, n=6)
    meshes = [textured_sphere("bilinear"), wall]
    cam = _cam(48)
    d = torch.zeros(2, 3, dtype=F64)
    d[0, 0] = 1.0
    w = smooth_weight(48, 48, seed=4)
    grads = scalar_grad(meshes, cam, LIGHTS, "translation", d, w, spp=16, seeds=range(4))
    interior = scalar_grad(meshes, cam, LIGHTS, "translation", d, w, spp=16, seeds=range(2), terms="interior")
    # an eighth-pixel step: the wall's nearest-texel edges (see FD_CASES)
    fds = scalar_fd(meshes, cam, LIGHTS, "translation", d, 0.125 * 2.4 / cam.fx, w, spp=256, seeds=range(100, 104))
    ok, diff, se = agree(grads, fds)
    print(f"textured sphere before a textured wall: auto {grads.mean():.2f}, interior {interior.mean():.2f}, "
          f"FD {fds.mean():.2f}")
    assert ok, (grads, fds, diff, se)


def test_directional_shadow_and_light_direction_gradients_match_finite_differences():
    sc = scenes.sphere_floor(48)
    lights = [torchigd.DirectionalLight((-0.3, -1.0, -0.4), 2.0), torchigd.AmbientLight(0.1)]
    w = smooth_weight(48, 48, seed=4)
    for key, d, step, base in (("translation", sc.direction, sc.step, None),
                               ("light_direction", torch.tensor([1.0, 0, 0], dtype=F64), 0.01,
                                {"light_direction": torch.tensor([-0.3, -1.0, -0.4], dtype=F64)})):
        grads = scalar_grad(sc.meshes, sc.cam, lights, key, d, w, spp=16, seeds=range(4), base=base)
        interior = scalar_grad(sc.meshes, sc.cam, lights, key, d, w, spp=16, seeds=range(2), base=base,
                               terms="interior")
        fds = scalar_fd(sc.meshes, sc.cam, lights, key, d, step, w, spp=64, seeds=range(100, 104), base=base)
        ok, diff, se = agree(grads, fds)
        print(f"sun over a floor, {key}: auto {grads.mean():.2f}, interior {interior.mean():.2f}, FD {fds.mean():.2f}")
        assert ok, (key, grads, fds, diff, se)


# ---- loading --------------------------------------------------------------------------------------------

def test_spot_loads_with_its_texture_and_its_seams_welded():
    spot = torchigd.Mesh.load(os.path.join(DATA, "spot", "spot_triangulated.obj"),
                              texture=os.path.join(DATA, "spot", "spot_texture.png"))
    assert spot.texture.shape == (1024, 1024, 3) and spot.corner_uv.shape == (len(spot.faces), 3, 2)
    assert spot.bvh.num_welded_vertices < len(spot.vertices) and spot.bvh.num_open_edges == 0  # seams are not edges
    merged = trimesh.load(os.path.join(DATA, "spot", "spot_triangulated.obj"), process=True, force="mesh")
    plain = torchigd.Mesh(merged.vertices, merged.faces)  # the same surface, no seams at all
    cam = torchigd.Camera.look_at((2.0, 0.8, 2.5), (0, 0.1, 0.2), fov=35, width=32, height=32)
    e = [torchigd.explain(m, cam, {}, wrt="translation").edges["primary_edges"] for m in (spot, plain)]
    assert e[0] == e[1]


def test_obj_with_material_glb_and_ply_carry_their_appearance(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=2)
    uv = np.random.default_rng(0).random((len(s.vertices), 2))
    from PIL import Image

    img = Image.fromarray((checker(4) * 255).astype(np.uint8))
    tm = trimesh.Trimesh(s.vertices, s.faces, visual=trimesh.visual.TextureVisuals(
        uv=uv, material=trimesh.visual.material.SimpleMaterial(image=img)), process=False)
    tm.export(tmp_path / "tex.obj")
    assert (tmp_path / "material.png").exists() or any(p.suffix == ".png" for p in tmp_path.iterdir())
    obj = torchigd.Mesh.load(tmp_path / "tex.obj")
    assert obj.texture is not None and obj.texture.shape == (4, 4, 3) and obj.corner_uv is not None
    tm.export(tmp_path / "tex.glb")
    glb = torchigd.Mesh.load(tmp_path / "tex.glb")
    assert glb.texture is not None and glb.texture.shape == (4, 4, 3)
    cv = trimesh.Trimesh(s.vertices, s.faces, vertex_colors=np.tile([255, 0, 0, 255], (len(s.vertices), 1)),
                         process=False)
    cv.export(tmp_path / "c.ply")
    ply = torchigd.Mesh.load(tmp_path / "c.ply")
    np.testing.assert_allclose(ply.vertex_colors[0], [1.0, 0.0, 0.0])


@pytest.mark.parametrize("kwargs, match", [
    (dict(uv=np.zeros((5, 2))), "uv"),
    (dict(uv="tex"), "uv"),
    (dict(texture=np.zeros((4, 4))), "texture"),
    (dict(texture=np.full((4, 4, 3), np.nan)), "texture.*NaN"),
    (dict(texture=-np.ones((4, 4, 3))), "texture.*non-negative"),
    (dict(vertex_colors=-np.ones((12, 3))), "vertex_colors.*non-negative"),
    (dict(face_colors=np.ones((3, 3))), "face_colors"),
    (dict(texture_filter="cubic"), "texture_filter"),
    (dict(normals=np.zeros((12, 3))), "normals"),
    (dict(vertex_colors=np.ones((12, 3)), face_colors=np.ones((20, 3))), "one colour source"),
])
def test_bad_appearance_is_named(kwargs, match):
    s = trimesh.creation.icosphere(subdivisions=0)
    kw = dict(kwargs)
    if "texture" in kw and "uv" not in kw:
        kw["uv"] = np.zeros((12, 2))
    with pytest.raises((ValueError, TypeError), match=match):
        torchigd.Mesh(s.vertices, s.faces, **kw)


def test_a_texture_outside_the_objs_folder_is_refused(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "in").mkdir()
    (tmp_path / "out" / "t.png").write_bytes(b"")
    (tmp_path / "in" / "m.mtl").write_text("newmtl m\nmap_Kd ../out/t.png\n")
    (tmp_path / "in" / "m.obj").write_text("mtllib m.mtl\nusemtl m\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                          "f 1/1 2/2 3/3\n")
    with pytest.raises(ValueError, match="outside the mesh's folder"):
        torchigd.Mesh.load(tmp_path / "in" / "m.obj")
