"""Drives the C++ boundary of a sanitizer build of torchigd._tracer (run by
tests/test_sanitizers.py under AddressSanitizer + UndefinedBehaviorSanitizer).
Imports the extension by path, without torch, and uses only numpy."""
import importlib.util
import sys

import numpy as np

spec = importlib.util.spec_from_file_location("torchigd._tracer", sys.argv[1])
T = importlib.util.module_from_spec(spec)
spec.loader.exec_module(T)


def params(M, L, t=None, B=1, V=1, cam_z=3.0):
    """The kernels' params dict (a leading batch axis B, V views)."""
    R = np.tile(np.eye(3), (B, M, 1, 1))
    cam_R = np.tile(np.diag([1.0, -1.0, -1.0]), (B, V, 1, 1))
    cam_t = np.tile([0.0, 0.0, cam_z], (B, V, 1)) + np.arange(V)[None, :, None] * [0.1, 0, 0]
    return dict(R=R, t=np.zeros((B, M, 3)) if t is None else np.broadcast_to(t, (B, M, 3)).copy(),
                albedo=np.full((B, M, 3), 0.7), light_vec=np.tile([[1.0, 2.0, 3.0]], (B, L, 1)),
                light_I=np.full((B, L, 3), 10.0), cam_R=cam_R, cam_t=cam_t,
                intr=np.tile([40.0, 40.0, 8.0, 6.0], (B, V, 1)), background=np.full((B, 3), 0.1))


def tangents(p, K):
    return {k: np.random.default_rng(K).normal(size=(K,) + v.shape) for k, v in p.items()}


def settings(w, h, filt, spp, M, L, edges=False, channels=(1, 0, 0, 0, 0, 0), kinds=None):
    return T.Settings(width=w, height=h, filter=filt, spp=spp, seed=3, channels=list(channels),
                      light_kinds=list(kinds or [0] * L), pivots=np.zeros((M, 3)), mesh_size=[3.5] * M,
                      light_rmin_rel=1e-4, ray_eps_rel=1e-6, grazing_cos=1e-3, threads=2, primary_edges=edges,
                      shadow_edges=edges, edge_spp=8.0, intersection_pairs=[0, 1] if edges and M > 1 else [])


# a tetrahedron plus degenerate faces, with uv, smooth normals and a texture
V = np.array([[-1, -1, -1], [1, -1, 1], [-1, 1, 1], [1, 1, -1], [0, 0, 0.0]])
F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3], [4, 4, 4], [0, 0, 1]])
mesh = T.MeshBVH(V, F)
rng = np.random.default_rng(0)
uv = rng.uniform(-2, 3, size=(len(F), 3, 2)).astype(np.float32)
normals = rng.normal(size=(len(F), 3, 3))
normals = (normals / np.linalg.norm(normals, axis=2, keepdims=True)).astype(np.float32)
tex = rng.uniform(size=(5, 7, 3))
looks = [T.Look(corner_uv=uv, corner_normal=normals, texture=tex, grad_texture=True),
         T.Look(vertex_color=rng.uniform(size=(len(V), 3)), grad_vertex_color=True)]
plain = [T.Look(), T.Look(face_color=np.ones((len(F), 3), np.float32))]
for bad in (np.array([[0, 1, 9]]), np.array([[0, 1]])):
    try:
        T.MeshBVH(V, bad)
        raise SystemExit("expected an error")
    except ValueError:
        pass

for (w, h) in ((1, 1), (7, 3), (33, 17)):
    for filt in (0, 1, 2):
        for budget, edges in ((0, False), (1, True), (1 << 26, True)):
            for lk in (looks, plain):
                s = settings(w, h, filt, 3, 2, 3, edges, channels=(1, 1, 1, 1, 1, 1), kinds=[0, 1, 2])
                p = params(2, 3, t=np.array([[0.0, 0, 0], [0.5, 0.2, -0.3]]), B=2, V=2)
                img, ids, cache, _, _ = T.render_image([mesh, mesh], s, p, lk, budget)
                g, ag = T.render_gradient([mesh, mesh], s, p, lk, np.ones(img.shape), cache)
                d = T.render_tangent([mesh, mesh], s, p, lk, tangents(p, 3), None, cache)
                assert np.all(np.isfinite(img)) and np.all(np.isfinite(d)) and all(np.all(np.isfinite(v)) for v in g.values())
                p1 = params(2, 3, t=np.array([[0.0, 0, 0], [0.5, 0.2, -0.3]]), V=2)
                recs = T.trace_records([mesh, mesh], s, p1, lk)
                p2 = params(2, 3, t=np.array([[0.01, 0, 0], [0.5, 0.2, -0.3]]), V=2)
                T.shade_image(recs, s, p2, lk)
                T.shade_tangent(recs, s, p2, lk, tangents(p2, 2), None)
                T.shade_gradient(recs, s, p2, lk, np.ones((2, h, w, s.channels)))
                T.trace_rays_only([mesh, mesh], s, p, lk)
# boundary terms: an open quad (boundary edges) behind the tetrahedron, the camera between, an edge crossing
# behind the camera, a directional light, and the topology flags
Q = np.array([[-4, -4, -2], [4, -4, -2], [4, 4, -2], [-4, 4, -2.0]])
quad = T.MeshBVH(Q, np.array([[0, 1, 2], [0, 2, 3]]))
assert quad.is_planar and not quad.is_convex and quad.num_edges == 5 and mesh.is_convex  # degenerate faces ignored
for cam_z in (3.0, 0.5, -1.5):
    s = settings(16, 12, 2, 1, 2, 2, True, channels=(1, 1, 1, 0, 0, 0), kinds=[0, 1])
    p = params(2, 2, cam_z=cam_z)
    p["light_vec"] = np.array([[[1.0, 2.0, 3.0], [0.2, -1.0, -0.5]]])
    c = T.edge_counts([mesh, quad], s, p, [T.Look(), T.Look()])
    print(cam_z, c)
    g, _ = T.render_gradient([mesh, quad], s, p, [T.Look(), T.Look()], np.ones((1, 1, 12, 16, 5)))
    d = T.render_tangent([mesh, quad], s, p, [T.Look(), T.Look()], tangents(p, 1))
    assert np.all(np.isfinite(d)) and all(np.all(np.isfinite(v)) for v in g.values()), (cam_z, c)
# moved far: samples behind the camera and outside the image
s = settings(9, 9, 2, 2, 1, 1)
recs = T.trace_records([mesh], s, params(1, 1), [T.Look()])
for t in ([0, 0, 5.0], [0, 0, 50.0], [1e6, 0, 0]):
    T.shade_image(recs, s, params(1, 1, t=np.array([t])), [T.Look()])
    T.shade_gradient(recs, s, params(1, 1, t=np.array([t])), [T.Look()], np.ones((1, 9, 9, 3)))
hits = T.intersect([mesh], params(1, 0), np.zeros((1, 3)), 2, np.random.default_rng(0).normal(size=(1000, 3)),
                   np.random.default_rng(1).normal(size=(1000, 3)))
for bad in (lambda: T.render_gradient([mesh], s, params(1, 1), [T.Look()], np.ones(5)),
            lambda: T.render_image([mesh, mesh], s, params(1, 1), [T.Look()]),
            lambda: T.render_image([mesh], s, params(1, 1), [T.Look(corner_uv=np.zeros((2, 3, 2), np.float32))]),
            lambda: T.filter_profile(7, np.zeros(3))):
    try:
        bad()
        raise SystemExit("expected an error")
    except ValueError:
        pass
T.filter_profile(2, np.linspace(-3, 3, 101))
for kind in (0, 1, 2):
    T.light_term(kind, np.zeros(3), np.array([0, 0, 1.0]), np.array([0, 0.5, -1.0]), 1e-6)
print("sanitizer driver: ok")
