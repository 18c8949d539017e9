"""Memory does not grow with spp: a render keeps at most SAMPLE_CACHE_MB of
its hits for the backward and re-traces the rest (same seed, same samples)."""
import subprocess
import sys
import textwrap

import torch

import torchigd
import torchigd.rendering as rendering

SCRIPT = textwrap.dedent("""
    import resource, sys, torch, trimesh, torchigd
    s = trimesh.creation.icosphere(subdivisions=4)
    mesh = torchigd.Mesh(s.vertices, s.faces)
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=96, height=96)
    t = torch.zeros(int(sys.argv[2]), 1, 3, requires_grad=True) if len(sys.argv) > 2 else torch.zeros(3, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=[torchigd.PointLight((2, 3, 4), 30.0)],
                          spp=int(sys.argv[1]))
    img.sum().backward()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
""")


def _peak_mb(spp, batch=None):
    args = [str(spp)] + ([str(batch)] if batch else [])
    out = subprocess.run([sys.executable, "-c", SCRIPT, *args], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def test_peak_memory_bounded_whatever_the_spp():
    low, high, higher = _peak_mb(4), _peak_mb(1024), _peak_mb(4096)
    # at 4096 spp the sphere's hits would take ~1 GB as records; 1024 spp already fills the cache budget
    assert high - low < rendering.SAMPLE_CACHE_MB + 40, (low, high)
    assert abs(higher - high) < 40, (high, higher)


def test_batch_shares_the_cache_budget():
    single, batch = _peak_mb(1024), _peak_mb(1024, batch=4)
    # four elements, each of which alone would fill the budget: they split it
    assert batch - single < 40, (single, batch)


def test_cached_and_retraced_backward_agree_bit_for_bit(sphere, monkeypatch):
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=40, height=40)
    lights = [torchigd.PointLight((2, 3, 4), 30.0)]
    grads = []
    for budget_mb in (0, 0.05, 1024):  # nothing kept, some bands kept, all kept
        monkeypatch.setattr(rendering, "SAMPLE_CACHE_MB", budget_mb)
        t = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        img = torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=8)
        (img * img).sum().backward()
        grads.append(t.grad.clone())
    assert torch.equal(grads[0], grads[1]) and torch.equal(grads[0], grads[2])


EDGE_SCRIPT = textwrap.dedent("""
    import os, resource, sys, torch
    sys.path.insert(0, os.path.join({tests!r}, "..", "examples"))
    import scenes, torchigd
    sc = scenes.bunny_wall(32)
    t = torch.zeros(2, 3, requires_grad=True)
    img = torchigd.render(sc.meshes, sc.cam, {{"translation": t}}, lights=sc.lights, spp=1, terms="all",
                          edge_spp=float(sys.argv[1]))
    img.sum().backward()
    e = torchigd.explain(sc.meshes, sc.cam, {{"translation": t}}, lights=sc.lights, edge_spp=float(sys.argv[1]))
    print(e.edges["primary_samples"] + e.edges["shadow_samples"])
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
""")


def test_edge_samples_stream_in_batches_so_memory_does_not_grow_with_edge_spp():
    import os

    def run(edge_spp):
        out = subprocess.run([sys.executable, "-c", EDGE_SCRIPT.format(tests=os.path.dirname(__file__)),
                              str(edge_spp)], capture_output=True, text=True, check=True)
        samples, mb = out.stdout.strip().splitlines()[-2:]
        return int(samples), float(mb)

    (n_low, low), (n_high, high) = run(16), run(4096)
    assert n_high > 1_500_000 and n_high > 50 * n_low  # stored whole, these would take > 250 MB
    assert high - low < 60, (low, high)
