"""Bad input raises ValueError/TypeError naming the argument, at the Python boundary."""
import numpy as np
import pytest
import torch

import torchigd

V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
F = np.array([[0, 1, 2]])


@pytest.fixture(scope="module")
def tri():
    return torchigd.Mesh(V, F)


@pytest.fixture(scope="module")
def cam():
    return torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=8, height=8)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(vertices=np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), faces=F), ValueError, "vertices.*NaN"),
        (dict(vertices=np.array([[0, 0, np.inf], [1, 0, 0], [0, 1, 0]]), faces=F), ValueError, "vertices.*Inf"),
        (dict(vertices=V[:, :2], faces=F), ValueError, "vertices.*shape"),
        (dict(vertices=V.astype(str), faces=F), TypeError, "vertices"),
        (dict(vertices=V, faces=np.array([[0, 1, 3]])), ValueError, "faces.*indices"),
        (dict(vertices=V, faces=np.array([[0, 1, -1]])), ValueError, "faces.*indices"),
        (dict(vertices=V, faces=np.array([[0, 1, 2, 0]])), ValueError, "faces.*triangles"),
        (dict(vertices=V, faces=np.array([[0.5, 1, 2]])), TypeError, "faces.*integer"),
        (dict(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), int)), ValueError, "vertices.*empty"),
        (dict(vertices=V, faces=np.zeros((0, 3), int)), ValueError, "faces.*empty"),
        (dict(vertices=V, faces=F, albedo=(1, 2)), ValueError, "albedo"),
        (dict(vertices=V, faces=F, albedo=-0.5), ValueError, "albedo.*non-negative"),
        (dict(vertices=V, faces=F, pivot=(0, 0)), ValueError, "pivot"),
    ],
)
def test_bad_mesh(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        torchigd.Mesh(**kwargs)


def test_bad_mesh_torch_input():
    with pytest.raises(ValueError, match="vertices.*NaN"):
        torchigd.Mesh(torch.tensor([[0.0, 0, float("nan")], [1, 0, 0], [0, 1, 0]]), torch.tensor([[0, 1, 2]]))


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(width=0), ValueError, "width"),
        (dict(height=-3), ValueError, "height"),
        (dict(width=2.5), TypeError, "width"),
        (dict(fov=0.0), ValueError, "fov"),
        (dict(fov=180.0), ValueError, "fov"),
        (dict(fov=float("nan")), ValueError, "fov"),
        (dict(eye=(0, 0, 0), target=(0, 0, 0)), ValueError, "eye, target"),
        (dict(up=(0, 0, 1)), ValueError, "up.*parallel"),
        (dict(up=(0, 0, 0)), ValueError, "up"),
        (dict(eye=(0, np.nan, 4)), ValueError, "eye.*NaN"),
        (dict(target=(0, 0)), ValueError, "target.*shape"),
    ],
)
def test_bad_look_at(kwargs, exc, match):
    args = dict(eye=(0, 0, 4), target=(0, 0, 0), up=(0, 1, 0), fov=40.0, width=8, height=8)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        torchigd.Camera.look_at(**args)


def test_bad_opencv():
    K = np.array([[50.0, 0, 4], [0, 50, 4], [0, 0, 1]])
    with pytest.raises(ValueError, match="R.*rotation"):
        torchigd.Camera.from_opencv(K, np.diag([1.0, 1.0, -1.0]), np.zeros(3), 8, 8)
    with pytest.raises(ValueError, match="K"):
        torchigd.Camera.from_opencv(np.eye(4), np.eye(3), np.zeros(3), 8, 8)
    with pytest.raises(ValueError, match="focal"):
        torchigd.Camera.from_opencv(np.diag([-1.0, 1, 1]), np.eye(3), np.zeros(3), 8, 8)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(position=(0, 0, np.inf)), ValueError, "position.*Inf"),
        (dict(position=(0, 0)), ValueError, "position.*shape"),
        (dict(position=(0, 0, 1), intensity=-1.0), ValueError, "intensity.*non-negative"),
        (dict(position=(0, 0, 1), intensity=np.nan), ValueError, "intensity.*NaN"),
        (dict(position=(0, 0, 1), intensity=(1, 2)), ValueError, "intensity"),
    ],
)
def test_bad_light(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        torchigd.PointLight(**kwargs)


@pytest.mark.parametrize(
    "params, kwargs, exc, match",
    [
        ({"translation": torch.tensor([0.0, float("nan"), 0])}, {}, ValueError, "translation.*NaN"),
        ({"translation": torch.tensor([0.0, float("inf"), 0])}, {}, ValueError, "translation.*Inf"),
        ({"translation": torch.zeros(2)}, {}, ValueError, "translation.*shape"),
        ({"translation": torch.zeros(2, 2)}, {}, ValueError, "translation.*shape"),
        ({"translation": torch.zeros(2, 3, 3)}, {}, ValueError, "translation.*shape"),
        ({"translation": torch.zeros(3, dtype=torch.complex64)}, {}, TypeError, "translation"),
        ({"translation": "up"}, {}, TypeError, "translation"),
        ({"translate": torch.zeros(3)}, {}, ValueError, "unknown key.*translate"),
        ([torch.zeros(3)], {}, TypeError, "params"),
        ({}, dict(spp=0), ValueError, "spp"),
        ({}, dict(spp=1.5), TypeError, "spp"),
        ({}, dict(seed=-1), ValueError, "seed"),
        ({}, dict(filter="lanczos"), ValueError, "filter"),
        ({}, dict(background=-1.0), ValueError, "background"),
        ({}, dict(background=float("nan")), ValueError, "background"),
        ({}, dict(lights=[object()]), TypeError, "lights\\[0\\]"),
        ({}, dict(threads=0), ValueError, "threads"),
    ],
)
def test_bad_render_call(tri, cam, params, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        torchigd.render(tri, cam, params, **kwargs)


def test_bad_scene_arguments(tri, cam):
    with pytest.raises(TypeError, match="meshes"):
        torchigd.render("bunny.obj", cam, {})
    with pytest.raises(ValueError, match="meshes"):
        torchigd.render([], cam, {})
    with pytest.raises(TypeError, match="cam"):
        torchigd.render(tri, "camera", {})


def test_unreadable_mesh_file(tmp_path):
    bad = tmp_path / "garbage.obj"
    bad.write_bytes(b"\x00\xff\x13 this is not a mesh \x00" * 10)
    with pytest.raises(ValueError, match="path"):
        torchigd.Mesh.load(bad)
    with pytest.raises(ValueError, match="path.*no such file"):
        torchigd.Mesh.load(tmp_path / "missing.ply")


def test_trimesh_accepted(cam):
    import trimesh

    tm = trimesh.creation.icosphere(subdivisions=2)
    a = torchigd.render(tm, cam, {}, lights=[torchigd.PointLight((0, 0, 4), 10.0)], spp=2)
    b = torchigd.render(torchigd.Mesh(tm.vertices, tm.faces), cam, {}, lights=[torchigd.PointLight((0, 0, 4), 10.0)],
                        spp=2)
    assert torch.equal(a, b) and a.max() > 0


def test_output_dtype_and_device(tri, cam):
    img = torchigd.render(tri, cam, {"translation": torch.zeros(3, dtype=torch.float64)}, spp=1)
    assert img.dtype == torch.float64 and img.shape == (8, 8, 3)
    img = torchigd.render(tri, cam, {}, spp=1)
    assert img.dtype == torch.get_default_dtype()
    assert cam.width == 8 and cam.height == 8


INF = float("inf")


@pytest.mark.parametrize(
    "params, match",
    [
        ({"translation": torch.tensor([0.0, 0.0, -INF])}, r"translation.*NaN or Inf"),
        ({"translation": torch.tensor([2e15, 0.0, 0.0])}, r"translation.*exceeds"),
        ({"rotation": torch.tensor([INF, 0.0, 0.0])}, r"rotation.*NaN or Inf"),
        ({"albedo": torch.tensor([0.5, -0.1, 0.5])}, r"albedo.*non-negative"),
        ({"albedo": torch.tensor([0.5, 1e31, 0.5])}, r"albedo.*exceeds"),
        ({"light_intensity": torch.tensor([-1.0, 1.0, 1.0])}, r"light_intensity.*non-negative"),
        ({"light_position": torch.tensor([0.0, float("nan"), 5.0])}, r"light_position.*NaN or Inf"),
        ({"camera_translation": torch.tensor([0.0, -3e15, 0.0])}, r"camera_translation.*exceeds"),
        ({"camera_rotation": torch.tensor([0.0, 0.0, -INF])}, r"camera_rotation.*NaN or Inf"),
        ({"camera_focal": torch.tensor([0.0, 10.0])}, r"camera_focal.*positive"),
        ({"camera_focal": torch.tensor([10.0, -1.0])}, r"camera_focal.*positive"),
        ({"camera_principal": torch.tensor([2e12, 4.0])}, r"camera_focal.*principal.*exceeds"),
    ],
)
def test_every_resolved_value_is_checked(tri, cam, params, match):
    """The one-pass bounds check of the kernels' inputs catches each kind of bad value in each
    input, and the message names it; values at the limits pass."""
    with pytest.raises(ValueError, match=match):
        torchigd.render(tri, cam, params, lights=[torchigd.PointLight((0, 0, 5), 1.0)], spp=1)


def test_values_at_the_limits_pass(tri, cam):
    f64 = torch.float64
    img = torchigd.render(tri, cam, {"albedo": torch.zeros(3, dtype=f64), "translation": torch.tensor([0.0, 0.0, -1e14], dtype=f64),
                                     "light_intensity": torch.tensor([0.0, 1e30, 0.0], dtype=f64)},
                          lights=[torchigd.PointLight((0, 0, 5), 1.0)], spp=1, background=1e30)
    assert torch.isfinite(img).all()
