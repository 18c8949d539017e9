"""Boundary terms (METHOD.md section 4): occlusion silhouettes and shadow
edges, judged against finite differences of independent renders on scenes
where the interior term alone is wrong; plus the consistency of their
reverse and forward modes, determinism and the automatic choice."""
import os
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh

import torchigd
from conftest import smooth_weight
from torchigd.finite_differences import (F64, agree, box3, image_fd, pixel_world_size, rel_l1, scalar_fd,
                                         scalar_grad)

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
import scenes  # noqa: E402

SIZE = 64


@pytest.mark.parametrize("name", list(scenes.ACCEPTANCE))
def test_scalar_loss_gradient_matches_finite_differences(name):
    sc = scenes.ACCEPTANCE[name](SIZE)
    w = smooth_weight(SIZE, SIZE, seed=3)
    args = (sc.meshes, sc.cam, sc.lights, sc.key, sc.direction)
    grads = scalar_grad(*args, w, spp=32, seeds=range(4))  # terms="auto"
    interior = scalar_grad(*args, w, spp=32, seeds=range(4), terms="interior")
    fds = scalar_fd(*args, sc.step, w, spp=128, seeds=range(100, 103))
    ok, diff, se = agree(grads, fds)
    ref = abs(fds.mean())
    print(f"{sc.name}: auto {grads.mean():.3f} (error {diff / ref:.1%}), interior only {interior.mean():.3f} "
          f"(error {abs(interior.mean() - fds.mean()) / ref:.1%}), FD {fds.mean():.3f}")
    assert ok, (grads, fds, diff, se)


@pytest.mark.parametrize("name", list(scenes.ACCEPTANCE))
def test_gradient_image_matches_finite_differences(name):
    size = 48
    sc = scenes.ACCEPTANCE[name](size)
    kw = dict(wrt=sc.key, direction=sc.direction, lights=sc.lights, spp=256)
    g = torchigd.gradient_image(sc.meshes, sc.cam, sc.params(), edge_spp=64, **kw).numpy()
    gi = torchigd.gradient_image(sc.meshes, sc.cam, sc.params(), terms="interior", **kw).numpy()
    fd = image_fd(sc.meshes, sc.cam, sc.lights, sc.key, sc.direction, sc.step, spp=1024, seeds=range(2))
    err, err_interior = rel_l1(box3(g), box3(fd)), rel_l1(box3(gi), box3(fd))
    print(f"{sc.name}: gradient image relative L1 (3x3 smoothed) {err:.3f}, interior only {err_interior:.3f}")
    assert err < 0.15


def _all_params(n_meshes, n_lights=1):
    return {"translation": torch.zeros(n_meshes, 3, dtype=F64), "rotation": torch.zeros(n_meshes, 3, dtype=F64),
            "camera_translation": torch.zeros(3, dtype=F64), "camera_rotation": torch.zeros(3, dtype=F64),
            "light_position": torch.tensor([[0.8, 1.2, 2.0]], dtype=F64)}


def _boundary_part_reverse_and_forward(sc, g, tangents, terms):
    p = {k: v.clone().requires_grad_(True) for k, v in _all_params(len(sc.meshes)).items()}
    (torchigd.render(sc.meshes, sc.cam, p, lights=sc.lights, spp=4, terms=terms) * g).sum().backward()
    reverse = sum(float((p[k].grad * tangents[k]).sum()) for k in p)
    forward = sum(float((g * torchigd.gradient_image(sc.meshes, sc.cam, _all_params(len(sc.meshes)), wrt=k,
                                                     direction=tangents[k], lights=sc.lights, spp=4,
                                                     terms=terms)).sum()) for k in tangents)
    return reverse, forward


def test_reverse_and_forward_modes_are_adjoint():
    """<g, J d> = <J^T g, d> for the boundary part alone: the backward and the
    jvp of the edge terms are written separately, so this checks one against the other."""
    sc = scenes.bunny_wall(32)
    gen = torch.Generator().manual_seed(0)
    g = torch.rand(32, 32, 3, generator=gen, dtype=F64)
    tangents = {k: torch.randn(v.shape, generator=gen, dtype=F64) for k, v in _all_params(2).items()}
    r_all, f_all = _boundary_part_reverse_and_forward(sc, g, tangents, "all")
    r_int, f_int = _boundary_part_reverse_and_forward(sc, g, tangents, "interior")
    boundary_r, boundary_f = r_all - r_int, f_all - f_int
    assert abs(boundary_r) > 1e-3 * abs(r_int)  # the scene has boundary terms
    assert boundary_r == pytest.approx(boundary_f, rel=1e-9)


def _linearised_against_fd(meshes, cam, lights, key, d, h, grad_seeds, fd_seeds, grad_spp=16):
    """Gradients (terms="auto", edge_spp 2 * grad_spp) and central differences at step h of the loss
    mean(img²) linearised at the rest pose (it weighs the bright surfaces beside the silhouettes)."""
    img = torchigd.render(meshes, cam, {}, lights=lights, spp=256, seed=9).double()
    w = 2 * img / img.numel()
    args = (meshes, cam, lights, key, d)
    return (scalar_grad(*args, w, spp=grad_spp, seeds=grad_seeds, edge_spp=2 * grad_spp),
            scalar_fd(*args, h, w, spp=512, seeds=fd_seeds))


@pytest.mark.parametrize("key, axis", [("translation", 1), ("translation", 0), ("translation", 2),
                                       ("rotation", 0), ("rotation", 1), ("rotation", 2)])
def test_the_bunny_before_a_wall_matches_finite_differences_along_each_axis(key, axis):
    """The acceptance scene moved along y (first), where the bunny's silhouette sweeps the wall; its
    y-gradient is a small difference of large terms, so it shows biases of either. The other
    translation and rotation axes guard against biases the acceptance tests' one direction misses.
    - A camera edge point must be tested for visibility by a segment to the point itself: a ray just
      outside the silhouette grazes the bunny's own faces beside the edge, and taking it for the test
      hid visible edge points (the gradient read 2.6x its finite differences).
    - The ray that finds what lies behind the silhouette must pass as close to it as float32 allows:
      beside a cusp of the contour the bunny's own far surface shows in a sliver that narrows to
      nothing at the cusp's vertex, and ten shadow-ray offsets out (about 0.003 px here) that ray
      jumped over it onto the wall (error 61%).
    Finite differences at a quarter pixel: at half a pixel their own truncation error is about 20%."""
    sc = scenes.bunny_wall(SIZE)
    d = torch.zeros(2, 3, dtype=F64)
    d[0, axis] = 1.0
    quarter_pixel = sc.step / 2 / (0.3 if key == "rotation" else 1.0)  # 0.3: about the bunny's radius
    grads, fds = _linearised_against_fd(sc.meshes, sc.cam, sc.lights, key, d, quarter_pixel, range(8), range(100, 106))
    ok, diff, se = agree(grads, fds)
    print(f"bunny before a wall, {key} {'xyz'[axis]}: auto {grads.mean():.3g}, FD {fds.mean():.3g} "
          f"(error {diff / abs(fds.mean()):.1%})")
    assert ok, (grads, fds, diff, se)


def _moved_along_its_axis_matches_fd(scene, grad_seeds, fd_seeds, rel=0.02, grad_spp=16):
    """scene() gives meshes, camera, lights, the axis the first mesh moves along and the distance
    that sets a pixel's size; its linearised loss's gradient must agree with finite differences
    (within rel of them plus three standard errors)."""
    meshes, cam, lights, axis, distance = scene()
    d = torch.zeros(2, 3, dtype=F64)
    d[0, axis] = 1.0
    quarter_pixel = 0.25 * pixel_world_size(cam, distance)
    grads, fds = _linearised_against_fd(meshes, cam, lights, "translation", d, quarter_pixel, range(grad_seeds),
                                        range(100, 100 + fd_seeds), grad_spp)
    ok, diff, se = agree(grads, fds, rel=rel)
    print(f"{scene.__name__}: auto {grads.mean():.5g}, FD {fds.mean():.5g} (error {diff / abs(fds.mean()):.1%}, se {se:.2g})")
    assert ok, (grads, fds, diff, se)


def _icosphere_edge_on_to_a_sun():
    """An icosphere lit along a direction that lies in one of its faces' planes (to rounding), its
    shadow on a wall seen alone; moved along y."""
    cam = torchigd.Camera.look_at(eye=(0.0, 0.1, 2.4), target=(-0.55, -0.5, -0.45), fov=8.0, width=SIZE, height=SIZE)
    return [scenes.sphere(0.3), scenes.wall()], cam, [torchigd.DirectionalLight((-0.8, -1.2, -2.0), 1.0)], 1, 2.4


def _box_under_a_sun_straight_down():
    """A box on its own over a floor: its four sides are edge-on, its top and bottom edges project to
    the same outline; moved along z (toward the camera)."""
    box = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    meshes = [torchigd.Mesh(box.vertices, box.faces, albedo=(0.7, 0.5, 0.4)),
              scenes.quad((0, -0.5, 0), (2.0, 0, 0), (0, 0, 2.0), albedo=(0.6, 0.6, 0.55))]
    cam = torchigd.Camera.look_at(eye=(0.9, 1.4, 2.0), target=(0.0, -0.4, 0.0), fov=30.0, width=SIZE, height=SIZE)
    lights = [torchigd.DirectionalLight((0.0, -1.0, 0.0), 2.0), torchigd.AmbientLight(0.2)]
    return meshes, cam, lights, 2, 2.6


@pytest.mark.parametrize("scene", [_icosphere_edge_on_to_a_sun, _box_under_a_sun_straight_down])
def test_a_face_edge_on_to_a_directional_light_keeps_the_shadow_gradient_unbiased(scene):
    """Where the light lies in a face's plane, whether that face's edges are light contours and
    whether a ray toward the light running along it is blocked where it leaves it are both decided
    by rounding. Decided edge by edge, the icosphere's shadow gradient read 8 % low (0.0204 against
    0.0222); the lit test cast from just outside the edge fixed it but made the box's bottom edges,
    behind its edge-on sides, count as outline beside the top edges (z -57 %). The shadow edges are
    now found with the light nudged off every such plane (kLightNudge)."""
    _moved_along_its_axis_matches_fd(scene, 6, 4)


def _small_sphere_over_a_large_ground_quad():
    """A ground quad 1000 units wide of two triangles: the rendered shadow rays leave it 1e-6 of its
    size off it, which moves the shadow the image shows by about a seventh of a pixel, and Embree's
    float hit on a face that large is coarse. Moved along x."""
    ground = scenes.quad((0, -0.3, 0), (500.0, 0, 0), (0, 0, 500.0), albedo=(0.6, 0.6, 0.55))
    cam = torchigd.Camera.look_at(eye=(0.0, 0.6, 0.9), target=(0.0, -0.3, 0.0), fov=20.0, width=SIZE, height=SIZE)
    return [scenes.sphere(0.05), ground], cam, [torchigd.PointLight((0.02, 0.5, 0.01), 1.0)], 0, 1.27


def _small_sphere_over_a_smooth_low_poly_sphere(axis=1, lights=None, smooth=True, far=(0.0, 0.0, 0.0), subdivisions=2):
    """A smooth-shaded icosphere of 320 faces (80 with subdivisions=1): its rendered shadow rays start
    from its terminator points, off its flat faces by up to a pixel. Moved along y. `far`: everything
    moved by it."""
    far = np.asarray(far, float)
    ball = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.5)
    big = torchigd.Mesh(ball.vertices + np.array([0.0, -0.6, 0.0]) + far, ball.faces, albedo=(0.6, 0.6, 0.55),
                        smooth=smooth)
    cam = torchigd.Camera.look_at(eye=tuple(far + (0.0, 0.6, 0.9)), target=tuple(far + (0.0, -0.1, 0.0)), fov=20.0,
                                  width=SIZE, height=SIZE)
    lights = lights or [torchigd.PointLight(tuple(far + (0.15, 0.6, 0.1)), 1.0)]
    return [scenes.sphere(0.05, centre=far), big], cam, lights, axis, 1.14


@pytest.mark.parametrize("scene", [_small_sphere_over_a_large_ground_quad, _small_sphere_over_a_smooth_low_poly_sphere])
def test_a_shadow_sample_sits_on_the_shadow_edge_the_image_shows(scene):
    """The shadow samples sat on the geometric shadow edge, off the one the rendered shadow rays
    draw: over the large quad the gradient read 50 % low, over the smooth sphere 11 % low."""
    _moved_along_its_axis_matches_fd(scene, 12, 12)


def _small_sphere_over_a_smooth_low_poly_sphere_moved_along_z():
    """The smooth-sphere scene moved along z, where the rendered edge's motion differs most from
    the geometric one's."""
    return _small_sphere_over_a_smooth_low_poly_sphere(axis=2)


SUN = (-0.5, -1.0, -0.3)


def _sun_and_ambient():
    return [torchigd.DirectionalLight(SUN, 1.5), torchigd.AmbientLight(0.1)]


def _small_sphere_over_a_smooth_low_poly_sphere_under_a_sun_moved_along_z():
    """The same under a directional light (its samples' rays start at the occluder's edge)."""
    sun = _sun_and_ambient()
    return _small_sphere_over_a_smooth_low_poly_sphere(axis=2, lights=sun)


def _small_sphere_over_an_80_face_smooth_sphere_under_a_sun_moved_along_z():
    """The sun scene over an 80-face receiver, whose terminator points stand far off its faces; the
    finite differences at an eighth of a pixel (at a quarter their truncation error is 1 % here)."""
    sun = _sun_and_ambient()
    meshes, cam, lights, axis, distance = _small_sphere_over_a_smooth_low_poly_sphere(axis=2, lights=sun, subdivisions=1)
    return meshes, cam, lights, axis, distance / 2


@pytest.mark.parametrize("scene", [_small_sphere_over_a_smooth_low_poly_sphere_moved_along_z,
                                   _small_sphere_over_a_smooth_low_poly_sphere_under_a_sun_moved_along_z,
                                   _small_sphere_over_an_80_face_smooth_sphere_under_a_sun_moved_along_z])
def test_a_shadow_edge_on_a_smooth_receiver_moves_as_the_image_shows_it(scene):
    """On a smooth receiver the image's shadow edge is where the terminator points, which stand off
    the faces and tilt against them, meet the shadow boundary. Its motion is the map that solves
    J dx = w + alpha d (J: the terminator point's derivative over the face), not the oblique
    projection onto the face (z read 7.7 % high); the line's motion is taken where the rendered
    ray leaves (2 % high at the point itself), and the test that the shadowed side is visible is
    made beside the rendered edge, not a pixel away at the geometric one (2 % high). Under the sun
    (3.6 % high before), where a tenth of the rendered edge points lie on the face beside the
    geometric hit's, those are solved there (1.3 % low when left at the hit). On the 80-face
    receiver the point takes six fixed-point steps: after three it was still up to 3 % of a face
    off, points near a face edge were solved across it from both faces and dropped (2.6 % low). Finite differences at a quarter pixel; tolerance 1 % plus three standard errors."""
    _moved_along_its_axis_matches_fd(scene, 32, 32, rel=0.01, grad_spp=64)


def test_a_seam_on_a_smooth_receiver_leaves_its_shadow_gradient_unchanged():
    """The smooth receiver of the sun scene split at every vertex (how a UV-mapped mesh stores its
    seams), its normals given per corner: the same surface and image, so the same gradient. Where a
    shadow sample's rendered edge point lies on the face beside its hit, that face is accepted when
    the two share a vertex; by input ids no face shared one across a seam, those samples stayed off
    the rendered edge, and the seamed receiver read 1 % below the welded one (1.5 % from its
    finite differences against 0.6 %). Vertices are now compared by welded position."""
    sun = _sun_and_ambient()
    welded, cam, lights, axis, _ = _small_sphere_over_a_smooth_low_poly_sphere(axis=2, lights=sun)
    big = welded[1]
    normals = trimesh.Trimesh(big.vertices, big.faces, process=False).vertex_normals[big.faces]
    seamed = [welded[0], scenes.unwelded(big, normals=normals)]
    img = torchigd.render(welded, cam, {}, lights=lights, spp=16).double()
    assert torch.equal(torchigd.render(seamed, cam, {}, lights=lights, spp=16).double(), img)
    d = torch.zeros(2, 3, dtype=F64)
    d[0, axis] = 1.0
    w = 2 * img / img.numel()
    a, b = (scalar_grad(m, cam, lights, "translation", d, w, spp=16, seeds=range(3), edge_spp=32) for m in (welded, seamed))
    assert np.allclose(b, a, rtol=1e-9, atol=0), (a, b)


def _small_sphere_over_a_smooth_sphere_far_from_the_origin():
    """The smooth-sphere scene under the sun, everything moved 2000 units up and 1000 back: shadow
    offsets grow with the coordinates (2 % of the scene's size here). Moved along z."""
    return _small_sphere_over_a_smooth_low_poly_sphere(axis=2, lights=[torchigd.DirectionalLight(SUN, 1.5)],
                                                       far=(0.0, 2000.0, -1000.0))


def test_a_scene_far_from_the_origin_keeps_its_camera_edge_gradient():
    """Where the surface behind a silhouette lies within ten shadow offsets of it, B is looked up
    that far outside; 2000 units from the origin that was 30 px, no longer the value beside the
    edge, and the gradient read -0.0119 against -0.0258 (-0.0051 before the smooth-receiver fixes;
    at the origin it agrees). Now at most kOutsideMaxPx. Float32 quantises the translated vertices to 1/13 of the finite differences'
    step here, so the tolerance is 5 %."""
    _moved_along_its_axis_matches_fd(_small_sphere_over_a_smooth_sphere_far_from_the_origin, 8, 8, rel=0.05,
                                     grad_spp=32)


def _sphere_sunk_into_a_floor_far_from_the_origin():
    """scenes.sunk_sphere with everything moved 600 units along x; moved along y. Shadow offsets
    grow with the coordinates: within offset / sine of their angle of the curve where the sphere
    meets the floor, either surface's rendered shadow rays start inside the other mesh, so the
    image is dark on both sides there, a band a fifth of a pixel wide here."""
    sc = scenes.sunk_sphere(SIZE)
    far = np.array([600.0, 0.0, 0.0])
    meshes = [torchigd.Mesh(m.vertices + far, m.faces, albedo=m.albedo) for m in sc.meshes]
    cam = torchigd.Camera.look_at(eye=tuple(far + (0.0, 0.9, 2.2)), target=tuple(far + (0.0, -0.15, 0.0)), fov=30.0,
                                  width=SIZE, height=SIZE)
    return meshes, cam, [torchigd.PointLight(tuple(far + (0.2, 1.0, 2.2)), 6.0)], 1, 2.2


def test_an_intersection_curve_far_from_the_origin_keeps_its_gradient():
    """The curve's two sides were shaded a quarter of a segment off it, inside that dark band once
    the band outgrew it: both read dark and the samples gave nothing (the gradient read half its
    finite differences 600 units out, 2 % low at 200; 34 % low in this view). The sides are now
    taken just outside the band, where the image's jumps are. Float32 quantises the translated
    vertices to about a seventy-fifth of the finite differences' step here: tolerance 4 %."""
    _moved_along_its_axis_matches_fd(_sphere_sunk_into_a_floor_far_from_the_origin, 8, 8, rel=0.04, grad_spp=32)


def _sphere_sunk_into_a_floor_under_a_sun_from_the_front():
    """scenes.sunk_sphere's geometry lit along (-0.3, -1, -0.6) with ambient 0.1, seen from the
    front; moved along y. The sun's terminator crosses the contact circle on its visible arc."""
    sc = scenes.sunk_sphere(SIZE)
    return sc.meshes, sc.cam, [torchigd.DirectionalLight((-0.3, -1.0, -0.6), 1.5), torchigd.AmbientLight(0.1)], 1, 2.2


def test_an_intersection_curve_is_shaded_close_beside_it():
    """Where the sun's terminator crosses the curve, the floor's shadow boundary meets the curve
    at a shallow angle, so the sides' values change with their distance from it: the intersection
    term grew linearly with that distance (20 shadow offsets / sine: the gradient read 17 % low,
    26 % with the floor 40 wide, whose offset is ten times larger). The sides are now 2 offsets
    off, still outside the band where their shadow rays would start inside the other mesh. About
    6 % is left, which does not follow the offset (README, Limits): the tolerance is 10 %."""
    _moved_along_its_axis_matches_fd(_sphere_sunk_into_a_floor_under_a_sun_from_the_front, 8, 8, rel=0.10, grad_spp=32)


def _small_sphere_over_a_flat_low_poly_sphere_moved_along_z():
    """The small sphere over the 320-face icosphere flat-shaded, under the point light; moved along z."""
    return _small_sphere_over_a_smooth_low_poly_sphere(axis=2, smooth=False)


def test_a_shadow_edge_that_steps_at_a_face_edge_gets_no_samples_there(kernel_constant):
    """Shadow rays leave a flat receiver along each face's own normal, so with a large offset (here
    0.02, as 2000 units from the origin) the image's shadow edge steps along the face edges it
    crosses: there it runs along the face edge, which does not move. A sample whose rendered point
    lies on neither face sat at the geometric edge, a few pixels off (6 % high)."""
    kernel_constant("RAY_EPS_REL", 0.012)
    _moved_along_its_axis_matches_fd(_small_sphere_over_a_flat_low_poly_sphere_moved_along_z, 16, 16,
                                     grad_spp=32)


def test_light_position_gradient_includes_the_moving_shadow():
    sc = scenes.sphere_floor(SIZE)
    w = smooth_weight(SIZE, SIZE, seed=4)
    base = {"light_position": torch.tensor([[0.4, 1.6, 0.6]], dtype=F64)}
    d = torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)
    args = (sc.meshes, sc.cam, sc.lights, "light_position", d)
    grads = scalar_grad(*args, w, spp=32, seeds=range(4), base=base)
    interior = scalar_grad(*args, w, spp=32, seeds=range(4), base=base, terms="interior")
    fds = scalar_fd(*args, 0.01, w, spp=128, seeds=range(100, 103), base=base)
    ok, diff, se = agree(grads, fds)
    print(f"light x: auto {grads.mean():.3f}, interior {interior.mean():.3f}, FD {fds.mean():.3f}")
    assert ok, (grads, fds, diff, se)
    assert not agree(interior, fds)[0]  # the shadow term is what makes the difference here


def _gradients(sc, **kw):
    p = {k: v.clone().requires_grad_(True) for k, v in _all_params(len(sc.meshes)).items()}
    img = torchigd.render(sc.meshes, sc.cam, p, lights=sc.lights, spp=4, **kw)
    (img * smooth_weight(*img.shape[:2])).sum().backward()
    return {k: v.grad.clone() for k, v in p.items()}


def test_boundary_gradients_are_deterministic_across_thread_counts():
    sc = scenes.bunny_wall(32)
    one, two, again = (_gradients(sc, terms="all", threads=t) for t in (1, 2, 2))
    for k in one:
        assert torch.equal(one[k], two[k]) and torch.equal(two[k], again[k]), k


def test_edge_spp_zero_is_the_interior_term_and_more_edge_samples_change_only_noise():
    sc = scenes.bunny_wall(32)
    zero, interior = _gradients(sc, terms="all", edge_spp=0), _gradients(sc, terms="interior")
    for k in zero:
        assert torch.equal(zero[k], interior[k]), k
    few, many = _gradients(sc, terms="all", edge_spp=2)["translation"], _gradients(sc, terms="all", edge_spp=64)["translation"]
    assert not torch.equal(few, many)
    assert float((few - many).abs().max()) < 0.2 * float(many.abs().max())


def test_auto_uses_no_boundary_term_where_none_is_needed():
    s = scenes.sphere(0.3)
    cam = scenes._camera(32)
    light = [torchigd.PointLight((1, 1, 2), 5.0)]
    scene = SimpleNamespace(meshes=[s], cam=cam, lights=light)
    auto, interior = _gradients(scene, terms="auto"), _gradients(scene, terms="interior")
    for k in auto:
        assert torch.equal(auto[k], interior[k]), k
    e = torchigd.explain(s, cam, {"translation": torch.zeros(3)}, lights=light, wrt="translation")
    assert e.terms == ["interior"]
    assert any("only the constant background" in r for r in e.reasons)


def test_explain_reports_the_terms_and_why():
    sc = scenes.bunny_wall(32)
    e = torchigd.explain(sc.meshes, sc.cam, {"translation": torch.zeros(2, 3)}, lights=sc.lights, wrt="translation")
    assert e.terms == ["interior", "primary", "shadow"]
    assert any("mesh 0 can hide mesh 1 in the view" in r for r in e.reasons)
    assert not any("mesh 1 can hide mesh 0" in r for r in e.reasons)  # the bunny is on the camera's side of the wall
    assert any("light 0, mesh 0 can shadow mesh 1" in r for r in e.reasons)
    assert not any("mesh 1 can shadow mesh 0" in r for r in e.reasons)
    assert any("mesh 0 is not convex" in r for r in e.reasons)
    assert e.edges["primary_kept"] > 0 and e.edges["shadow_kept"] > 0
    assert "primary:" in str(e) and "shadow:" in str(e)
    cam_only = torchigd.explain(sc.meshes, sc.cam, {"camera_translation": torch.zeros(3)}, lights=sc.lights, wrt="camera_translation")
    assert cam_only.terms == ["interior", "primary"]
    assert any("only the camera moves" in r for r in cam_only.reasons)
    still = torchigd.explain(sc.meshes, sc.cam, {"albedo": torch.ones(2, 3)}, lights=sc.lights, wrt="albedo")
    assert still.terms == ["interior"]
    assert torchigd.explain(sc.meshes, sc.cam, {}, lights=sc.lights, terms="all").terms == ["interior", "primary", "shadow"]
    assert torchigd.explain(sc.meshes, sc.cam, {"translation": torch.zeros(2, 3)}, lights=sc.lights,
                            terms="interior").terms == ["interior"]
    grad = {"translation": torch.zeros(2, 3, requires_grad=True), "albedo": torch.ones(2, 3)}
    assert torchigd.explain(sc.meshes, sc.cam, grad, lights=sc.lights).differentiated == ["translation"]


def test_auto_samples_only_the_edges_of_meshes_that_can_hide_or_shadow_something():
    sc = scenes.sphere_floor(32)
    p = {"translation": torch.zeros(2, 3)}
    auto, every = (torchigd.explain(sc.meshes, sc.cam, p, lights=sc.lights, terms=t, wrt="translation") for t in ("auto", "all"))
    assert auto.terms == every.terms == ["interior", "primary", "shadow"]
    # the floor's four boundary edges are skipped: nothing lies beneath it, and the light is above it
    assert auto.edges["shadow_edges"] == every.edges["shadow_edges"] - 4
    assert auto.edges["shadow_kept"] > 0.5 * every.edges["shadow_kept"]
    assert auto.edges["shadow_samples"] < every.edges["shadow_samples"]


def test_shadow_samples_go_where_a_shadow_boundary_is_seen():
    """Each light contour edge is tried at its midpoint; edges whose shadow boundary is not seen
    there get a quarter of their share. Before this, under a third of the samples counted; the
    estimate stays unbiased (the FD tests above) because every edge keeps a positive share."""
    sc = scenes.bunny_wall(64)
    e = torchigd.explain(sc.meshes, sc.cam, {"translation": torch.zeros(2, 3)}, lights=sc.lights, wrt="translation").edges
    assert e["shadow_kept"] > 0.5 * e["shadow_samples"], e
    # a bunny alone: most of its shadow edges cast onto nothing, and they get few samples
    alone = torchigd.explain(sc.meshes[0], sc.cam, {"translation": torch.zeros(3)}, lights=sc.lights,
                             terms="shadow").edges
    assert alone["shadow_kept"] > 0.1 * alone["shadow_samples"], alone  # 4 % without the pilots


def test_contour_edges_whose_midpoint_and_ends_miss_get_fewer_samples(kernel_constant):
    """A light contour edge whose pilot fails at its midpoint is tried near both ends where that
    can save rays, and a camera contour edge at its midpoint and near both ends; if all fail it
    gets a twentieth of its share (EDGE_END_FLOOR; 1 turns the tries off). A bunny alone at 128²:
    most of its contour edges are hidden, have background behind or cast onto nothing, and they
    lose samples while those that count keep theirs."""
    sc = scenes.bunny_wall(128)
    counts = {}
    for floor in (1.0, 0.05):
        kernel_constant("EDGE_END_FLOOR", floor)
        counts[floor] = torchigd.explain(sc.meshes[0], sc.cam, {"translation": torch.zeros(3)}, lights=sc.lights,
                                         terms="all").edges
    off, on = counts[1.0], counts[0.05]
    for term in ("primary", "shadow"):
        assert on[f"{term}_samples"] < 0.6 * off[f"{term}_samples"], (term, on, off)
        assert on[f"{term}_kept"] > 0.9 * off[f"{term}_kept"], (term, on, off)


def _shadow_strip(size):
    """A card lit from above casts one edge's shadow onto a small receiver that catches only the
    stretch of that edge from 0.15 to 0.35 of its length: the pilots at its midpoint
    and near both ends all miss, so the edge that makes the whole gradient gets the end floor."""
    card = scenes.quad((0, 1, 0), (0.5, 0, 0), (0, 0, 0.5))
    receiver = scenes.quad((1.0, 0, -0.5), (0.3, 0, 0), (0, 0, 0.2))  # the shadow edge crosses it at x = 1
    cam = scenes._camera(size, eye=(1.6, 1.2, 0.4), target=(1.0, 0.0, -0.5))  # the card is out of the view
    d = torch.zeros(2, 3, dtype=F64)
    d[0, 0] = 1.0
    return SimpleNamespace(meshes=[card, receiver], cam=cam, lights=[torchigd.PointLight((0.0, 2.0, 0.0), 6.0)],
                           direction=d)


def test_the_end_floor_keeps_the_shadow_gradient_unbiased(kernel_constant):
    """Fails if the samples of an edge at the end floor are not weighted by its share (a fifth of
    the gradient) or if the end tries find the receiver (the edge would keep its samples)."""
    size = 48
    sc = _shadow_strip(size)
    kernel_constant("EDGE_END_FLOOR", 0.05)
    p = {"translation": torch.zeros(2, 3)}
    floored = torchigd.explain(sc.meshes, sc.cam, p, lights=sc.lights, wrt="translation").edges
    kernel_constant("EDGE_END_FLOOR", 1.0)
    quarter = torchigd.explain(sc.meshes, sc.cam, p, lights=sc.lights, wrt="translation").edges
    kernel_constant("EDGE_END_FLOOR", 0.05)
    assert floored["shadow_samples"] < 0.25 * quarter["shadow_samples"], (floored, quarter)  # every edge floored
    assert floored["shadow_kept"] > 0, floored
    w = smooth_weight(size, size, seed=3)
    args = (sc.meshes, sc.cam, sc.lights, "translation", sc.direction)
    grads = scalar_grad(*args, w, spp=16, seeds=range(6))
    interior = scalar_grad(*args, w, spp=16, seeds=range(2), terms="interior")
    fds = scalar_fd(*args, 0.75 / sc.cam.fx, w, spp=64, seeds=range(100, 103))
    ok, diff, se = agree(grads, fds)
    print(f"shadow strip: auto {grads.mean():.1f} +- {se:.1f}, interior {interior.mean():.1f}, FD {fds.mean():.1f}")
    assert ok, (grads, fds, diff, se)
    assert not agree(interior, fds)[0]  # the shadow term makes the whole gradient here


def test_the_end_floor_keeps_the_occlusion_gradient_unbiased(kernel_constant):
    """A card moves before a small patch that lies behind only the stretch from 0.15 to 0.35 of
    its right edge: the tries at that edge's midpoint and near both ends all find background
    behind, so the edge that makes the occlusion term gets the end floor. Fails if its samples
    are not weighted by their share (the term would all but vanish) or if the tries find the patch."""
    size = 48
    light = [torchigd.PointLight((0.5, 0.8, 2.5), 6.0)]
    card = scenes.quad((0, 0, 0.3), (0.4, 0, 0), (0, 0.4, 0), albedo=(0.8, 0.5, 0.3))
    patch = scenes.quad((0.55, -0.257, -0.3), (0.25, 0, 0), (0, 0.103, 0), albedo=(0.3, 0.6, 0.8))
    meshes, cam = [card, patch], scenes._camera(size)
    p = {"translation": torch.zeros(2, 3)}
    kernel_constant("EDGE_END_FLOOR", 1.0)
    every = torchigd.explain(meshes, cam, p, lights=light, wrt="translation").edges
    kernel_constant("EDGE_END_FLOOR", 0.05)
    floored = torchigd.explain(meshes, cam, p, lights=light, wrt="translation").edges
    assert floored["primary_samples"] < 0.25 * every["primary_samples"], (floored, every)  # every edge floored
    d = torch.zeros(2, 3, dtype=F64)
    d[0, 0] = 1.0
    w = smooth_weight(size, size, seed=3)
    args = (meshes, cam, light, "translation", d)
    grads = scalar_grad(*args, w, spp=16, seeds=range(8))
    interior = scalar_grad(*args, w, spp=16, seeds=range(2), terms="interior")
    fds = scalar_fd(*args, 0.75 / cam.fx, w, spp=64, seeds=range(100, 103))
    ok, diff, se = agree(grads, fds)
    print(f"card before a patch: auto {grads.mean():.1f} +- {se:.1f}, interior {interior.mean():.1f}, "
          f"FD {fds.mean():.1f}")
    assert ok, (grads, fds, diff, se)
    assert not agree(interior, fds)[0]  # the occlusion term is what makes the difference


def test_primary_samples_go_where_a_surface_is_seen_behind(kernel_constant):
    """Silhouette edges near which no camera sample hit anything deeper (hidden edges, background
    behind) get a quarter of their share of the primary samples (csrc/depth_guide.h; floor 1 turns
    the guide off). Two spheres, one partly behind the other: 3 % of the samples count without it."""
    sc = scenes.overlapping(64)
    counts = {}
    for floor in (1.0, 0.25):
        kernel_constant("PRIMARY_GUIDE_FLOOR", floor)
        counts[floor] = torchigd.explain(sc.meshes, sc.cam, {"translation": torch.zeros(2, 3)}, lights=sc.lights,
                                         terms="primary").edges
    off, on = counts[1.0], counts[0.25]
    assert off["primary_kept"] < 0.05 * off["primary_samples"], off
    assert on["primary_samples"] < 0.5 * off["primary_samples"], (on, off)
    assert on["primary_kept"] > 0.08 * on["primary_samples"], on
    assert on["primary_kept"] > 0.8 * off["primary_kept"], (on, off)  # the edges that count keep their samples
    # larger images get no guide (noting their hits costs more there than it saves)
    big = scenes.overlapping(128)
    at_128 = []
    for floor in (1.0, 0.25):
        kernel_constant("PRIMARY_GUIDE_FLOOR", floor)
        at_128.append(torchigd.explain(big.meshes, big.cam, {"translation": torch.zeros(2, 3)}, lights=big.lights,
                                       terms="primary").edges["primary_samples"])
    assert at_128[0] == at_128[1], at_128


def test_primary_guide_leaves_the_boundary_term_unbiased(kernel_constant):
    """The guided edges' samples are weighted by their share. A card 1 % of the camera distance in
    front of a wall: the gap is within the guide's margin, so every edge of the card gets the floor,
    yet over seeds the primary term's part of the gradient has the same mean as without the guide."""
    card = scenes.quad((0, 0, 0), (0.3, 0, 0), (0, 0.2, 0), albedo=(0.9, 0.8, 0.3))
    meshes, cam = [card, scenes.wall(z=-0.024)], scenes._camera(32)
    lights = [torchigd.PointLight((0.5, 1.0, 2.5), 6.0)]
    parts, samples = {}, {}
    for floor in (1.0, 0.25):
        kernel_constant("PRIMARY_GUIDE_FLOOR", floor)
        samples[floor] = torchigd.explain(meshes, cam, {"translation": torch.zeros(2, 3)}, lights=lights,
                                          terms="primary", spp=4).edges["primary_samples"]
        rows = []
        for seed in range(16):
            g = {}
            for terms in ("primary", "interior"):
                t = torch.zeros(2, 3, dtype=F64, requires_grad=True)
                img = torchigd.render(meshes, cam, {"translation": t}, lights=lights, spp=4, seed=seed, terms=terms)
                (img * smooth_weight(32, 32, seed=1)).sum().backward()
                g[terms] = t.grad[0].numpy()
            rows.append(g["primary"] - g["interior"])  # the same interior samples: the boundary part alone
        parts[floor] = np.array(rows)
    assert samples[0.25] < 0.3 * samples[1.0], samples  # every edge got the floor
    mean = {f: p.mean(0) for f, p in parts.items()}
    se = np.sqrt(sum(p.var(0, ddof=1) / len(p) for p in parts.values()))
    big = np.abs(mean[1.0]) > 10 * se  # the components the term moves
    assert big.any(), (mean, se)
    assert np.all(np.abs(mean[0.25] - mean[1.0])[big] < 4 * se[big]), (mean, se)


def test_primary_guide_is_the_same_for_kept_and_retraced_hits(kernel_constant):
    """The guide is built from the hits the backward walks, whether the forward kept them or the
    backward traces them again: the same boundary samples, bit for bit."""
    sc = scenes.bunny_self(32)
    grads = []
    for budget_mb in (0, 1024):  # nothing kept, all kept
        kernel_constant("SAMPLE_CACHE_MB", budget_mb)
        t = torch.zeros(3, dtype=F64, requires_grad=True)
        img = torchigd.render(sc.meshes, sc.cam, {"translation": t}, lights=sc.lights, spp=4, terms="primary")
        (img * img).sum().backward()
        grads.append(t.grad.clone())
    assert torch.equal(grads[0], grads[1]), grads


def test_auto_skips_shadows_of_meshes_that_cannot_reach_one_another():
    a, b = scenes.sphere(0.2, centre=(-1.0, 0, 0)), scenes.sphere(0.2, centre=(1.0, 0, 0))
    cam = scenes._camera(32, eye=(0, 0, 4))
    e = torchigd.explain([a, b], cam, {"translation": torch.zeros(2, 3)}, lights=[torchigd.PointLight((0, 0, 4), 5.0)], wrt="translation")
    assert e.terms == ["interior"]


@pytest.mark.parametrize("terms, edge_spp, match", [
    ("edges", 4, "terms"), (None, 4, "terms"), ("auto", -1, "edge_spp"), ("auto", "4", "edge_spp"),
    ("auto", float("nan"), "edge_spp"), ("auto", 1e9, "edge_spp"),
])
def test_bad_term_arguments_are_named(terms, edge_spp, match):
    sc = scenes.sphere_floor(16)
    with pytest.raises((ValueError, TypeError), match=match):
        torchigd.render(sc.meshes, sc.cam, sc.params(), lights=sc.lights, terms=terms, edge_spp=edge_spp)
    with pytest.raises((ValueError, TypeError), match="wrt"):
        torchigd.explain(sc.meshes, sc.cam, sc.params(), lights=sc.lights, wrt="position")


def test_mesh_topology_flags():
    import trimesh

    torus = trimesh.creation.torus(1.0, 0.3)
    two = trimesh.util.concatenate([trimesh.creation.icosphere(2), trimesh.creation.icosphere(2).apply_translation([3, 0, 0])])
    box = trimesh.creation.box()
    assert scenes.sphere(1.0).bvh.is_convex and box.is_convex
    assert torchigd.Mesh(box.vertices, box.faces).bvh.is_convex
    assert not torchigd.Mesh(torus.vertices, torus.faces).bvh.is_convex
    assert not torchigd.Mesh(two.vertices, two.faces).bvh.is_convex  # convex parts, but they can hide each other
    assert not scenes.unit_bunny().bvh.is_convex
    q = scenes.quad((0, 0, 0), (1, 0, 0), (0, 1, 0))
    assert q.bvh.is_planar and not q.bvh.is_convex and q.bvh.num_edges == 5
    half = trimesh.creation.icosphere(2)
    half = half.submesh([np.where(half.triangles_center[:, 2] > 0)[0]], append=True)
    assert not torchigd.Mesh(half.vertices, half.faces).bvh.is_convex  # open: can be seen from inside


@pytest.mark.parametrize("case", ["camera_near_wall", "wall_edge_behind_camera", "leaving_frame", "grazing_wall",
                                  "light_on_wall", "tiny_scene", "huge_scene"])
def test_boundary_terms_stay_finite_at_the_extremes(case):
    bunny, w = scenes.unit_bunny(), scenes.wall()
    cam, light, scale = scenes._camera(32), torchigd.PointLight((0.8, 1.2, 2.0), 6.0), 1.0
    meshes = [bunny, w]
    if case == "camera_near_wall":
        cam = scenes._camera(32, eye=(0.0, 0.0, -0.44), target=(0.0, 0.0, 1.0))
    elif case == "wall_edge_behind_camera":
        meshes = [bunny, scenes.quad((0, 0, 0.5), (3, 0, 0), (0, 0, 3))]  # a floor through the camera's plane
        cam = scenes._camera(32, eye=(0.0, 0.3, 1.0))
    elif case == "leaving_frame":
        cam = scenes._camera(32, eye=(1.05, 0.1, 2.4), target=(1.05, 0.1, 0.0))
    elif case == "grazing_wall":
        cam = scenes._camera(32, eye=(0.0, 0.0, -0.4499), target=(0.0, 1.0, -0.45))
    elif case == "light_on_wall":
        light = torchigd.PointLight((0.3, 0.3, -0.45), 1.0)
    else:
        scale = 1e-3 if case == "tiny_scene" else 1e3
        meshes = [torchigd.Mesh(m.vertices * scale, m.faces) for m in meshes]
        cam = scenes._camera(32, eye=(0.0, 0.1 * scale, 2.4 * scale))
        light = torchigd.PointLight((0.8 * scale, 1.2 * scale, 2.0 * scale), 6.0 * scale**2)
    p = {"translation": torch.zeros(2, 3, dtype=F64, requires_grad=True),
         "rotation": torch.zeros(2, 3, dtype=F64, requires_grad=True),
         "camera_translation": torch.zeros(3, dtype=F64, requires_grad=True)}
    img = torchigd.render(meshes, cam, p, lights=[light], spp=4, terms="all")
    (img * smooth_weight(32, 32)).sum().backward()
    for k, v in p.items():
        assert torch.isfinite(v.grad).all(), (case, k, v.grad)


def test_batched_params_get_the_boundary_terms_of_each_element():
    sc = scenes.bunny_wall(24)
    w = smooth_weight(24, 24)
    offsets = [torch.zeros(2, 3, dtype=F64), torch.tensor([[0.05, 0, 0], [0, 0, 0]], dtype=F64)]
    singles = []
    for o in offsets:
        t = o.clone().requires_grad_(True)
        (torchigd.render(sc.meshes, sc.cam, {"translation": t}, lights=sc.lights, spp=4) * w).sum().backward()
        singles.append(t.grad)
    tb = torch.stack(offsets).requires_grad_(True)
    (torchigd.render(sc.meshes, sc.cam, {"translation": tb}, lights=sc.lights, spp=4) * w).sum().backward()
    for b in range(2):
        assert torch.allclose(tb.grad[b], singles[b], rtol=1e-12, atol=1e-15)


def _first_hit_except(meshes, origin, direction, skip, tnear=0.0, tfar=np.inf):
    """The boundary terms' single ray (csrc/hit_record.h) that passes through the faces in `skip`."""
    from torchigd import _op
    from torchigd.params import resolve

    cam = torchigd.Camera(1, 1, 1.0, 1.0, 0.5, 0.5, np.eye(3), np.zeros(3))
    r = resolve(None, meshes, [], [cam])
    call = _op._Call(_op.Config(tuple(m._uid for m in meshes), (), 1, 1, 1, 2, ("rgb",), 0, "interior", 0.0,
                                "float64"), 0, r.tensors, r.textures, r.vertex_colors)
    return _op._tracer().first_hit_except(call.bvhs(), call.arrays(), np.stack([m.pivot for m in meshes]),
                                          np.asarray(origin, float), np.asarray(direction, float), tnear, tfar,
                                          np.asarray(skip, np.int64).reshape(-1, 2))


def test_edge_rays_pass_through_the_faces_of_their_own_edge_only():
    # two squares facing the ray, at z = 1 (faces 0, 1) and z = 2 (faces 2, 3); a second mesh of one
    # square at z = 3: an edge's rays skip its own (mesh, face) pairs and nothing else
    quad = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    two = torchigd.Mesh(np.concatenate([quad + [0, 0, 1], quad + [0, 0, 2]]),
                        np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]))
    far = torchigd.Mesh(quad + [0, 0, 3], np.array([[0, 1, 2], [0, 2, 3]]))
    o, d = [0.3, -0.4, 0.0], [0.0, 0.0, 1.0]
    hit, mesh, front, t = _first_hit_except([two, far], o, d, [])
    assert hit and mesh == 0 and front in (0, 1) and t == pytest.approx(1.0)
    hit, mesh, back, t = _first_hit_except([two, far], o, d, [[0, front]])
    assert hit and mesh == 0 and back in (2, 3) and t == pytest.approx(2.0)
    hit, mesh, _, t = _first_hit_except([two, far], o, d, [[0, front], [0, back]])
    assert hit and mesh == 1 and t == pytest.approx(3.0)
    # the same face index on another mesh is not skipped, nor is anything beyond tfar
    hit, mesh, face, t = _first_hit_except([two, far], o, d, [[1, front]])
    assert hit and (mesh, face) == (0, front)
    assert not _first_hit_except([two, far], o, d, [[0, front], [0, back]], tfar=2.5)[0]
