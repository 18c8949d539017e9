"""The tracer's first hits against an independent tracer (trimesh.ray on embreex)."""
import numpy as np
import pytest
import trimesh

import torchigd


def _random_rays(mesh_tm, n, rng):
    lo, hi = mesh_tm.bounds
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    origins = c + r * rng.normal(size=(n, 3)) / np.sqrt(3) * 1.5
    # aim at random points inside the bounding box, so most rays hit
    targets = lo + (hi - lo) * rng.uniform(size=(n, 3))
    return origins, targets - origins


def _oracle_first_hits(mesh_tm, origins, dirs):
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    locs, ray_idx, tri = RayMeshIntersector(mesh_tm).intersects_location(origins, unit, multiple_hits=False)
    t = np.full(len(origins), np.inf)
    face = np.full(len(origins), -1)
    t[ray_idx] = np.linalg.norm(locs - origins[ray_idx], axis=1) / np.linalg.norm(dirs[ray_idx], axis=1)
    face[ray_idx] = tri
    return t, face


@pytest.mark.parametrize("name", ["bunny", "torus"])
def test_first_hits_match_trimesh(name, bunny_trimesh):
    if name == "bunny":
        tm = bunny_trimesh
    else:
        tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=64, minor_sections=32)
    rng = np.random.default_rng(1)
    origins, dirs = _random_rays(tm, 20000, rng)
    mesh = torchigd.Mesh(tm.vertices, tm.faces)
    ours = {k: v.numpy() for k, v in torchigd.intersect(mesh, origins, dirs).items()}
    t_ref, face_ref = _oracle_first_hits(tm, origins, dirs)
    hit_ours, hit_ref = np.isfinite(ours["t"]), np.isfinite(t_ref)
    assert hit_ref.mean() > 0.3, "the test rays should mostly hit"
    agree = (hit_ours == hit_ref)
    both = hit_ours & hit_ref
    rel = np.abs(ours["t"][both] - t_ref[both]) / t_ref[both]
    agree[both] &= rel < 1e-4
    assert agree.mean() >= 0.999, f"only {agree.mean():.5f} of rays agree"


def test_intersect_respects_translation(sphere):
    o = np.array([[0.0, 0.0, 5.0]])
    d = np.array([[0.0, 0.0, -1.0]])
    import torch

    hits = torchigd.intersect(sphere, o, d, params={"translation": torch.tensor([0.0, 0.0, 1.0])})
    assert abs(hits["t"][0] - 3.0) < 2e-3  # sphere top at z = 2 (icosphere radius 1)
    miss = torchigd.intersect(sphere, o, d, params={"translation": torch.tensor([5.0, 0.0, 0.0])})
    assert miss["mesh"][0] == -1 and np.isinf(miss["t"][0].item())
