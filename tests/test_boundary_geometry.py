"""The boundary terms and terms="auto" depend on a scene's geometry only, not
on how its meshes are encoded (winding, welding, duplicate sheets) nor on
where it sits or how large it is (issue 16). Each scene renders the same
picture as a clean one; its gradient must agree with finite differences."""
import _thread
import os
import sys
import threading
import time

import numpy as np
import pytest
import torch

import torchigd
from conftest import smooth_weight
from torchigd.finite_differences import F64, agree, scalar_fd, scalar_grad

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
import scenes  # noqa: E402

SIZE = 64


@pytest.mark.parametrize("name", list(scenes.ROBUSTNESS))
def test_gradient_matches_finite_differences(name):
    sc = scenes.ROBUSTNESS[name](SIZE)
    w = smooth_weight(SIZE, SIZE, seed=3)
    args = (sc.meshes, sc.cam, sc.lights, sc.key, sc.direction)
    grads = scalar_grad(*args, w, spp=16, seeds=range(4))
    fds = scalar_fd(*args, sc.step, w, spp=64, seeds=range(100, 104))
    ok, diff, se = agree(grads, fds)
    interior = scalar_grad(*args, w, spp=16, seeds=range(2), terms="interior")
    print(f"{sc.name}: auto {grads.mean():.2f} ± {grads.std(ddof=1) / 2:.2f}, FD {fds.mean():.2f} ± "
          f"{fds.std(ddof=1) / 2:.2f} (error {diff / abs(fds.mean()):.1%}); interior only {interior.mean():.2f}")
    assert ok, (grads, fds, diff, se)


@pytest.mark.parametrize("offset, scale", [((10.0, 0, 0), 1.0), ((0, 0, 0), 1e-3), ((0, 0, 0), 1e3),
                                           ((1e4, -3e3, 2e3), 1e3), ((0.02, 0.0, 0.0), 1e-3)])
def test_topology_flags_do_not_depend_on_placement_or_scale(offset, scale):
    b = scenes.unit_bunny()
    moved = torchigd.Mesh(b.vertices * scale + np.asarray(offset), b.faces)
    assert not moved.bvh.is_convex
    s = scenes.sphere(0.3)
    assert torchigd.Mesh(s.vertices * scale + np.asarray(offset), s.faces).bvh.is_convex
    q = scenes.quad((0, 0, 0), (1, 0, 0), (0, 0.5, 0.5))
    assert torchigd.Mesh(q.vertices * scale + np.asarray(offset), q.faces).bvh.is_planar


def test_winding_welding_and_duplicate_sheets_do_not_change_the_topology():
    s = scenes.sphere(0.3)
    flipped = scenes.mixed_winding(16).meshes[0]
    loose = scenes.unwelded(s)
    for m in (flipped, loose):
        assert m.bvh.is_convex and m.bvh.num_edges == s.bvh.num_edges
        assert m.bvh.num_welded_vertices == len(s.vertices)
    card = scenes.two_sheet_card(16).meshes[0]
    assert card.bvh.num_edges == 5 and card.bvh.is_planar and card.bvh.num_non_manifold_edges == 0


def test_unwelded_mesh_gets_the_terms_cost_and_gradient_of_the_welded_one():
    sc = scenes.sphere_floor(SIZE)
    loose = [scenes.unwelded(sc.meshes[0]), scenes.unwelded(sc.meshes[1])]
    p = {"translation": torch.zeros(2, 3)}
    welded_e, loose_e = (torchigd.explain(m, sc.cam, p, lights=sc.lights, wrt="translation") for m in (sc.meshes, loose))
    assert welded_e.terms == loose_e.terms
    for k in ("primary_edges", "primary_samples", "shadow_edges", "shadow_samples"):
        assert loose_e.edges[k] == welded_e.edges[k], k  # the same work, so the same cost
    w = smooth_weight(SIZE, SIZE, seed=3)
    a = scalar_grad(sc.meshes, sc.cam, sc.lights, sc.key, sc.direction, w, spp=8, seeds=range(4))
    b = scalar_grad(loose, sc.cam, sc.lights, sc.key, sc.direction, w, spp=8, seeds=range(4))
    # the edges come in another order (welded ids follow the file's vertex order), so the noise differs
    assert agree(a, b, rel=0.02)[0], (a, b)


def test_coincident_copies_in_two_meshes_count_once():
    q = scenes.quad((0, 0, 0), (0.3, 0, 0), (0, 0.3, 0))
    copy = torchigd.Mesh(q.vertices.copy(), q.faces[:, ::-1].copy())
    cam = scenes._camera(32)
    one = torchigd.explain([q, scenes.wall()], cam, {"translation": torch.zeros(2, 3)}, terms="primary")
    two = torchigd.explain([q, copy, scenes.wall()], cam, {"translation": torch.zeros(3, 3)}, terms="primary")
    assert two.edges["primary_edges"] == one.edges["primary_edges"]


def test_explain_reports_meshes_passing_through_each_other():
    sc = scenes.sunk_sphere(32)
    e = torchigd.explain(sc.meshes, sc.cam, {"translation": torch.zeros(2, 3)}, lights=sc.lights, wrt="translation")
    assert any("pass through each other" in r for r in e.reasons)
    assert e.edges["intersection_segments"] > 0 and e.edges["intersection_kept"] > 0
    assert "intersections:" in str(e)
    apart = scenes.sphere_floor(32)  # resting above the floor: boxes apart, nothing sampled
    e2 = torchigd.explain(apart.meshes, apart.cam, {"translation": torch.zeros(2, 3)}, lights=apart.lights, wrt="translation")
    assert not any("pass through" in r for r in e2.reasons) and e2.edges["intersection_segments"] == 0


def _interrupted_after(delay, fn):
    timer = threading.Timer(delay, _thread.interrupt_main)
    timer.start()
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        fn()
    elapsed = time.perf_counter() - t0
    timer.join()
    return elapsed


def test_ctrl_c_stops_a_long_boundary_backward(ctrl_c):
    sc = scenes.bunny_wall(64)
    t = torch.zeros(2, 3, dtype=F64, requires_grad=True)
    # a first backward imports torch modules lazily: let that happen before Ctrl-C can land in it
    torchigd.render(sc.meshes, sc.cam, {"translation": t}, lights=sc.lights, spp=1).sum().backward()
    img = torchigd.render(sc.meshes, sc.cam, {"translation": t}, lights=sc.lights, spp=1, edge_spp=2e4)
    elapsed = _interrupted_after(0.3, lambda: img.sum().backward())  # the edge samples alone take many seconds
    assert elapsed < 0.3 + 1.0, elapsed
    img = torchigd.render(sc.meshes, sc.cam, {"translation": t}, lights=sc.lights, spp=1)
    img.sum().backward()  # the next call works
    assert torch.isfinite(t.grad).all()


def test_ctrl_c_stops_shade_and_its_jvp(ctrl_c):
    sc = scenes.bunny_wall(96)
    samples = torchigd.trace(sc.meshes, sc.cam, {}, lights=sc.lights, spp=512)
    elapsed = _interrupted_after(0.3, lambda: [torchigd.shade(samples, {"translation": torch.zeros(2, 3, dtype=F64)})
                                               for _ in range(100)])
    assert elapsed < 0.3 + 1.0, elapsed
    import torch.autograd.forward_ad as fwAD

    def jvps():
        for _ in range(100):
            with fwAD.dual_level():
                t = fwAD.make_dual(torch.zeros(2, 3, dtype=F64), torch.ones(2, 3, dtype=F64))
                torchigd.shade(samples, {"translation": t})
    elapsed = _interrupted_after(0.3, jvps)
    assert elapsed < 0.3 + 1.0, elapsed


def _contour_count(mesh, eye):
    """Contour generators seen from `eye`, by the textbook test on trimesh's face adjacency:
    the opposite vertices c, d of edge (a, b) lie on one side of the plane through eye, a, b."""
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    a, b = (tm.vertices[tm.face_adjacency_edges[:, k]] for k in range(2))
    c, d = (tm.vertices[tm.face_adjacency_unshared[:, k]] for k in range(2))
    m = np.cross(a - eye, b - a)
    s0, s1 = np.einsum("ij,ij->i", m, c - a), np.einsum("ij,ij->i", m, d - a)
    return int(np.count_nonzero((s0 * s1 >= 0) & ((s0 != 0) | (s1 != 0))))


def test_contour_edges_match_the_textbook_test():
    """The kernel tests contours on each edge's precomputed face planes; the edges it finds,
    seen from the camera and from a point light, are those of the cross-product test."""
    bunny = torchigd.Mesh.load(os.path.join(os.path.dirname(__file__), "..", "examples", "data", "bunny.obj"))
    centre = bunny.vertices.mean(axis=0)
    size = float(np.linalg.norm(np.ptp(bunny.vertices, axis=0)))
    eye, light = centre + size * np.array([0.3, 0.4, 2.5]), centre + size * np.array([-1.5, 2.0, 0.7])
    cam = torchigd.Camera.look_at(eye, centre, fov=60, width=32, height=32)  # the whole mesh in view
    e = torchigd.explain(bunny, cam, {"translation": torch.zeros(3)}, lights=torchigd.PointLight(light, 1.0),
                         terms="all")
    assert bunny.bvh.num_open_edges == 0
    assert e.edges["primary_edges"] == _contour_count(bunny, eye) > 100
    assert e.edges["shadow_edges"] == _contour_count(bunny, light) > 100


def _prefilter_cases():
    import trimesh

    bunny = torchigd.Mesh.load(os.path.join(os.path.dirname(__file__), "..", "examples", "data", "bunny.obj"))
    box = trimesh.creation.box().subdivide().subdivide()
    sheet = (box.vertices * [1.0, 1.0, 0.0], box.faces)  # a box pressed flat: folds of 180 degrees, zero sides
    g = np.stack(np.meshgrid(np.arange(6.0), np.arange(6.0), indexing="ij"), -1).reshape(-1, 2)
    quads = [(i * 6 + j, i * 6 + j + 1, (i + 1) * 6 + j + 1, (i + 1) * 6 + j) for i in range(5) for j in range(5)]
    open_grid = (np.c_[g, 0.1 * np.sin(g.sum(1))], [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))])
    degenerate = (np.r_[bunny.vertices, bunny.vertices[:1]], np.r_[bunny.faces, [[0, 1, len(bunny.vertices)]]])
    return {
        "bunny": bunny,
        "bunny tiny and far away": torchigd.Mesh(bunny.vertices * 1e-6 + 1e3, bunny.faces),
        "sheet folded onto itself": torchigd.Mesh(*sheet),
        "open grid": torchigd.Mesh(*open_grid),
        "with a zero-area face": torchigd.Mesh(*degenerate),
    }


@pytest.mark.parametrize("name", ["bunny", "bunny tiny and far away", "sheet folded onto itself", "open grid",
                                  "with a zero-area face"])
def test_contour_prefilter_keeps_every_contour(name):
    """The float32 prefilter of the contour scan (csrc/mesh_edges.cpp: contour_candidates) drops
    only edges the double test rejects: the same contours as testing every edge, from eyes far,
    near, inside, on vertices and on face planes (where a side is exactly zero), and along
    directions; and it leaves few edges for the double test."""
    mesh = _prefilter_cases()[name]
    v = mesh.vertices
    lo, hi = v.min(0), v.max(0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    rng = np.random.default_rng(7)
    eyes = [centre + size * d * r for r in (0.3, 1.0, 3.0, 1e4) for d in rng.normal(size=(4, 3))]
    eyes += [v[i] for i in rng.integers(0, len(v), 6)]                      # on vertices: sides exactly 0
    eyes += [v[f].mean(0) + 2.0 * (v[f[1]] - v[f[0]]) for f in mesh.faces[rng.integers(0, len(mesh.faces), 6)]]
    tested = []
    for eye in eyes:
        got, n = mesh.bvh.contour_edges(np.asarray(eye, float), True, True)
        want, _ = mesh.bvh.contour_edges(np.asarray(eye, float), True, False)
        assert got == want
        tested.append(n)
    for d in list(rng.normal(size=(6, 3))) + [np.array([0.0, 0.0, 1.0]), np.array([1e-9, 0.0, 0.0])]:
        got, _ = mesh.bvh.contour_edges(d, False, True)
        assert got == mesh.bvh.contour_edges(d, False, False)[0]
    if name == "bunny":  # seen from outside, the double test sees a few per cent of the edges
        assert np.median(tested) < 0.1 * mesh.bvh.num_edges
