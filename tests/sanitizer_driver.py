"""Drives the C++ boundary of a sanitizer build of torchigd._tracer (run by
tests/test_sanitizers.py under AddressSanitizer + UndefinedBehaviorSanitizer).
Imports the extension by path, without torch, and uses only numpy."""
import importlib.util
import sys

import numpy as np

spec = importlib.util.spec_from_file_location("torchigd._tracer", sys.argv[1])
T = importlib.util.module_from_spec(spec)
spec.loader.exec_module(T)


def params(M, L, t=None):
    R = np.tile(np.eye(3), (M, 1, 1))
    return T.ParamSet(meshes=M, lights=L, R=R, t=np.zeros((M, 3)) if t is None else t, albedo=np.full((M, 3), 0.7),
                      light_pos=np.tile([[1.0, 2.0, 3.0]], (L, 1)), light_I=np.full((L, 3), 10.0),
                      cam_R=np.diag([1.0, -1.0, -1.0]), cam_t=np.array([0.0, 0.0, 3.0]))


def settings(w, h, filt, spp, M, edges=False):
    return T.Settings(width=w, height=h, fx=w * 1.2, fy=w * 1.2, cx=w / 2, cy=h / 2, filter=filt, spp=spp, seed=3,
                      background=np.array([0.1, 0.2, 0.3]), pivots=np.zeros((M, 3)), mesh_size=[3.5] * M,
                      light_rmin_rel=1e-4, ray_eps_rel=1e-5, grazing_cos=1e-3, threads=2, primary_edges=edges,
                      shadow_edges=edges, edge_spp=8.0, intersection_pairs=[0, 1] if edges and M > 1 else [])


# a tetrahedron plus degenerate faces
V = np.array([[-1, -1, -1], [1, -1, 1], [-1, 1, 1], [1, 1, -1], [0, 0, 0.0]])
F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3], [4, 4, 4], [0, 0, 1]])
mesh = T.MeshBVH(V, F)
for bad in (np.array([[0, 1, 9]]), np.array([[0, 1]])):
    try:
        T.MeshBVH(V, bad)
        raise SystemExit("expected an error")
    except ValueError:
        pass

for (w, h) in ((1, 1), (7, 3), (33, 17)):
    for filt in (0, 1, 2):
        for budget, edges in ((0, False), (1, True), (1 << 26, True)):
            s = settings(w, h, filt, 3, 2, edges)
            p = params(2, 2, t=np.array([[0.0, 0, 0], [0.5, 0.2, -0.3]]))
            img, cache = T.render_image([mesh, mesh], s, p, budget)
            g = T.render_gradient([mesh, mesh], s, p, np.ones((h, w, 3)), cache)
            d = T.render_tangent([mesh, mesh], s, p, params(2, 2), cache)
            assert np.all(np.isfinite(img)) and np.all(np.isfinite(d)) and all(np.all(np.isfinite(v)) for v in g.values())
            recs = T.trace_records([mesh, mesh], s, p)
            p2 = params(2, 2, t=np.array([[0.01, 0, 0], [0.5, 0.2, -0.3]]))
            T.shade_image(recs, s, p2)
            T.shade_tangent(recs, s, p2, params(2, 2))
            T.shade_gradient(recs, s, p2, np.ones((h, w, 3)))
            T.trace_rays_only([mesh, mesh], s, p)
# boundary terms: an open quad (boundary edges) behind the tetrahedron, the camera between, an edge crossing
# behind the camera, and the topology flags
Q = np.array([[-4, -4, -2], [4, -4, -2], [4, 4, -2], [-4, 4, -2.0]])
quad = T.MeshBVH(Q, np.array([[0, 1, 2], [0, 2, 3]]))
assert quad.is_planar and not quad.is_convex and quad.num_edges == 5 and mesh.is_convex  # degenerate faces ignored
for cam_z in (3.0, 0.5, -1.5):
    s = settings(16, 12, 2, 1, 2, True)
    p = params(2, 2)
    p = T.ParamSet(meshes=2, lights=2, R=np.tile(np.eye(3), (2, 1, 1)), t=np.zeros((2, 3)), albedo=np.full((2, 3), 0.7),
                   light_pos=np.array([[1.0, 2.0, 3.0], [0.0, 0.0, -2.0]]), light_I=np.full((2, 3), 10.0),
                   cam_R=np.diag([1.0, -1.0, -1.0]), cam_t=np.array([0.0, 0.0, cam_z]))
    c = T.edge_counts([mesh, quad], s, p)
    print(cam_z, dict(c))
    g = T.render_gradient([mesh, quad], s, p, np.ones((12, 16, 3)))
    d = T.render_tangent([mesh, quad], s, p, params(2, 2))
    assert np.all(np.isfinite(d)) and all(np.all(np.isfinite(v)) for v in g.values()), (cam_z, c)
# moved far: samples behind the camera and outside the image
s = settings(9, 9, 2, 2, 1)
recs = T.trace_records([mesh], s, params(1, 1))
for t in ([0, 0, 5.0], [0, 0, 50.0], [1e6, 0, 0]):
    T.shade_image(recs, s, params(1, 1, t=np.array([t])))
    T.shade_gradient(recs, s, params(1, 1, t=np.array([t])), np.ones((9, 9, 3)))
hits = T.intersect([mesh], params(1, 0), np.zeros((1, 3)), 2, np.random.default_rng(0).normal(size=(1000, 3)),
                   np.random.default_rng(1).normal(size=(1000, 3)))
for bad in (lambda: T.render_gradient([mesh], s, params(1, 1), np.ones(5)),
            lambda: T.render_image([mesh, mesh], s, params(1, 1)),
            lambda: T.filter_profile(7, np.zeros(3))):
    try:
        bad()
        raise SystemExit("expected an error")
    except ValueError:
        pass
T.filter_profile(2, np.linspace(-3, 3, 101))
T.point_light_term(np.zeros(3), np.array([0, 0, 1.0]), np.zeros(3), 1e-6)
print("sanitizer driver: ok")
