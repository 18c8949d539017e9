"""Memory does not grow with spp: a render keeps at most SAMPLE_CACHE_MB of
its hits for the backward and re-traces the rest (same seed, same samples)."""
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

import torchigd
import torchigd.rendering as rendering
from torchigd import _op

SCRIPT = textwrap.dedent("""
    import resource, sys, torch, trimesh, torchigd
    torchigd._op.SAMPLE_CACHE_MB = float(sys.argv[3])
    s = trimesh.creation.icosphere(subdivisions=4)
    mesh = torchigd.Mesh(s.vertices, s.faces)
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=96, height=96)
    t = torch.zeros(int(sys.argv[2]), 1, 3, requires_grad=True) if int(sys.argv[2]) else torch.zeros(3, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=[torchigd.PointLight((2, 3, 4), 30.0)],
                          spp=int(sys.argv[1]))
    img.sum().backward()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
""")


def _peak_mb(spp, batch=0, budget_mb=rendering.SAMPLE_CACHE_MB):
    args = [str(spp), str(batch), str(budget_mb)]
    out = subprocess.run([sys.executable, "-c", SCRIPT, *args], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


# The sphere covers 39 % of its 96^2 image: its kept hits (24 bytes each) take ~85 MB a 1,000 spp,
# so a 32 MB budget is full from 1,024 spp on, and 4,096 spp would keep ~340 MB without one.
BUDGET_MB = 32


def test_peak_memory_bounded_whatever_the_spp():
    low, high, higher = (_peak_mb(spp, budget_mb=BUDGET_MB) for spp in (4, 1024, 4096))
    assert high - low < BUDGET_MB + 40, (low, high)
    assert abs(higher - high) < 40, (high, higher)


def test_batch_shares_the_cache_budget():
    single, batch = _peak_mb(1024, budget_mb=BUDGET_MB), _peak_mb(1024, batch=4, budget_mb=BUDGET_MB)
    # four elements, each of which alone would fill the budget: they split it
    assert batch - single < 40, (single, batch)


def _textured_smooth_sphere():
    # uv from the vertex directions (per corner, so that no face spans the seam); a 16x16 random texture
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v = np.asarray(s.vertices)
    uv = np.stack([np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi) + 0.5, np.arcsin(np.clip(v[:, 1], -1, 1)) / np.pi + 0.5], 1)
    corner = uv[s.faces]
    wrap = corner[..., 0].max(1) - corner[..., 0].min(1) > 0.5
    corner[wrap] = np.where(corner[wrap][..., :1] < 0.5, corner[wrap] + [1, 0], corner[wrap])
    tex = np.random.default_rng(0).uniform(0.2, 1.0, (16, 16, 3))
    return torchigd.Mesh(s.vertices, s.faces, uv=corner, texture=tex, smooth=True)


@pytest.mark.parametrize("scene", ["flat", "textured", "two meshes, one wound inside out"])
def test_cached_and_retraced_backward_agree_bit_for_bit(sphere, kernel_constant, no_pending_hits, scene):
    # textured + smooth: the kept hits' uv, texel taps and shading normals are recomputed by the
    # backward, and must come out the same whether a band was kept or traced again. A kept hit
    # stores its mesh and the sign of its face's normal, not the point and normal themselves:
    # the second mesh, wound the other way, is seen through normals the trace turned around.
    if scene == "flat":
        meshes = [sphere]
    elif scene == "textured":
        meshes = [_textured_smooth_sphere()]
    else:
        v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
        meshes = [torchigd.Mesh(v * 0.5 + [-0.6, 0, 0], f), torchigd.Mesh(v * 0.5 + [0.6, 0, 0], f[:, ::-1])]
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=40, height=40)
    lights = [torchigd.PointLight((2, 3, 4), 30.0)]
    n = len(meshes)
    grads, kept = [], []
    for budget_mb in (0, 0.05, 1024):  # nothing kept, some bands kept (2 blocks of hits), all kept
        kernel_constant("SAMPLE_CACHE_MB", budget_mb)
        t = torch.zeros(n, 3, dtype=torch.float64, requires_grad=True)
        w = torch.zeros(n, 3, dtype=torch.float64, requires_grad=True)
        before = _op.cached_bytes()
        img = torchigd.render(meshes, cam, {"translation": t, "rotation": w}, lights=lights, spp=8)
        kept.append(_op.cached_bytes() - before)
        (img * img).sum().backward()
        grads.append(torch.cat([t.grad, w.grad]))
    assert kept[0] == 0 < kept[1] < kept[2], kept
    assert grads[0].abs().min() > 0, grads[0]  # every mesh moves the image
    assert torch.equal(grads[0], grads[1]) and torch.equal(grads[0], grads[2]), grads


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

    (n_low, low), (n_high, high) = run(16), run(8192)
    assert n_high > 1_500_000 and n_high > 50 * n_low  # stored whole, these would take > 250 MB
    assert high - low < 60, (low, high)
