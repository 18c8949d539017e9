"""Shared pieces of the benchmarks: the bunny scene, timing, tables."""
from __future__ import annotations

import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "examples"))

from render_bunny import bunny_scene  # noqa: E402


def framed_scene(mesh, size, direction=(0.0, 0.0, 1.0), light_direction=(1.0, 2.0, 3.0), lib=None):
    """The benchmarks' framing: a camera 2.2 mesh sizes from the mesh's centre along `direction`
    (fov 30), one point light 3.7 sizes away along `light_direction`. Returns the camera, the
    lights and a dict describing them (for other renderers). `lib`: the torchigd package to
    build them with (default torchigd; ab_builds.py passes another build's)."""
    import torchigd

    torchigd = lib or torchigd

    lo, hi = mesh.bounds()
    centre, diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    eye = centre + 2.2 * diag * d
    cam = torchigd.Camera.look_at(eye=eye, target=centre, fov=30.0, width=size, height=size)
    light_pos = centre + diag * np.asarray(light_direction, float)
    light = torchigd.PointLight(light_pos, 20.0 * diag * diag)
    desc = dict(vertices=mesh.vertices, faces=mesh.faces, eye=eye, target=centre, fov=30.0, size=size,
                light_pos=light_pos, light_intensity=20.0 * diag * diag, distance=2.2 * diag)
    return cam, [light], desc


def scaled_bunny_scene(size=256, lib=None):
    """The issue's benchmark scene: the bundled bunny centred and scaled x10,
    a camera 2.2 sizes away on +z (fov 30), one point light. Returns the mesh,
    camera, lights and a dict describing them (for other renderers); `lib` as in framed_scene."""
    import torchigd

    lib = lib or torchigd
    base = lib.Mesh.load(BUNNY)
    lo, hi = base.bounds()
    vertices = (base.vertices - (lo + hi) / 2) * 10.0
    mesh = lib.Mesh(vertices, base.faces, albedo=(0.8, 0.75, 0.7))
    cam, lights, desc = framed_scene(mesh, size, lib=lib)
    desc["albedo"] = (0.8, 0.75, 0.7)
    return mesh, cam, lights, desc


SPOT = os.path.join(HERE, "..", "examples", "data", "spot")
BUNNY = os.path.join(HERE, "..", "examples", "data", "bunny.obj")
FANDISK = os.path.join(HERE, "data", "fandisk.obj")
FANDISK_URL = "https://raw.githubusercontent.com/alecjacobson/common-3d-test-models/master/data/fandisk.obj"


def spot_mesh(texture=True, smooth=True, lib=None):
    """Keenan Crane's Spot (public domain, bundled in examples/data/spot); `lib` as in framed_scene."""
    import torchigd

    return (lib or torchigd).Mesh.load(os.path.join(SPOT, "spot_triangulated.obj"),
                              texture=os.path.join(SPOT, "spot_texture.png") if texture else None, smooth=smooth)


def spot_scene(size=256, texture=True, smooth=True, lib=None):
    """Spot seen from the front-left, one point light (the speed benchmarks' second mesh)."""
    mesh = spot_mesh(texture, smooth, lib)
    cam, lights, desc = framed_scene(mesh, size, direction=(0.9, 0.45, -1.4), light_direction=(-1.0, 1.5, -1.5),
                                     lib=lib)
    return mesh, cam, lights, desc


def fandisk_mesh(lib=None):
    """The fandisk CAD part (Hoppe et al. 1994), fetched once from alecjacobson/common-3d-test-models
    into benchmarks/data (not redistributed here); None when it cannot be fetched. `lib` as in framed_scene."""
    import torchigd

    torchigd = lib or torchigd

    if not os.path.exists(FANDISK):
        try:
            import urllib.request

            os.makedirs(os.path.dirname(FANDISK), exist_ok=True)
            urllib.request.urlretrieve(FANDISK_URL, FANDISK)
        except OSError as e:
            print(f"fandisk: not available ({e}); skipped")
            return None
    return torchigd.Mesh.load(FANDISK, albedo=(0.7, 0.72, 0.75))


def fandisk_scene(size=256, lib=None):
    mesh = fandisk_mesh(lib)
    if mesh is None:
        return None
    cam, lights, desc = framed_scene(mesh, size, direction=(1.0, 0.6, 0.8), light_direction=(1.5, 2.0, 1.0),
                                     lib=lib)
    return mesh, cam, lights, desc


def our_rays_only(meshes, cam, lights, spp):
    """A callable tracing exactly the primary and shadow rays of a render (same samples, same
    packets, torchigd's own instance scene and band, the same packets out of the scene's reach
    left out) with nothing else: what our layout costs. It returns the number of rays traced."""
    from torchigd import _op
    from torchigd.params import resolve
    from torchigd.rendering import _cameras, _config
    from torchigd.scene import as_light_list, as_mesh_list

    meshes, lights = as_mesh_list(meshes), as_light_list(lights)
    cams, _ = _cameras(cam)
    r = resolve({}, meshes, lights, cams)
    config = _config(meshes, lights, cams, ("rgb",), spp, "gaussian", None, "interior", 0.0, r.dtype, ())
    call = _op._Call(config, 0, r.tensors, r.textures, r.vertex_colors)
    settings, arrays, looks = call.settings(False), call.arrays(), call.looks()
    return lambda: _op._tracer().trace_rays_only(call.bvhs(), settings, arrays, looks)


def bare_embree(mesh, cam, lights, spp):
    """The independent baseline (benchmarks/probe): a flat Embree scene of the mesh, the same
    number of primary rays (spp per pixel) and one shadow ray per lit hit; no torchigd code."""
    from probe import BareEmbree

    probe = BareEmbree(mesh.vertices, mesh.faces)
    light = lights[0].position
    return lambda: probe.run(cam, light, spp)


def fd_steps(cam, distance):
    """Per-axis finite-difference steps of a translation: about half a pixel of image motion."""
    h = 0.5 * distance / cam.fx
    return [h, h, h * distance / 1.0]  # toward the camera: the silhouette moves by about size/2 * h / z


def fd_translation_gradient(meshes, cam, lights, moving, steps, spp, seeds, n_meshes=1):
    """Central differences of mean(img^2) along each axis of mesh `moving`'s translation
    (torchigd renders, common random numbers): mean over seeds and its standard error."""
    import torch

    import torchigd

    g = np.zeros((len(seeds), 3))
    for i, s in enumerate(seeds):
        for a in range(3):
            d = torch.zeros(n_meshes, 3, dtype=torch.float64)
            d[moving, a] = steps[a]
            p = [{"translation": sgn * (d if n_meshes > 1 else d[0])} for sgn in (1, -1)]
            vals = [float(torchigd.render(meshes, cam, q, lights=lights, spp=spp, seed=s).double().square().mean())
                    for q in p]
            g[i, a] = (vals[0] - vals[1]) / (2 * steps[a])
    return g.mean(0), g.std(0, ddof=1) / np.sqrt(len(seeds)) if len(seeds) > 1 else np.zeros(3)


def best_time(fn, repeat=5, warmup=1):
    """Minimum wall time of fn() over `repeat` runs after `warmup` runs (seconds)."""
    return interleaved_times({"f": fn}, repeat, warmup)["f"]


def interleaved_runs(fns: dict, repeat=15, warmup=1) -> dict:
    """Per function, its wall times (seconds) in `repeat` rounds, each round running every
    function once in turn (a, b, a, b, ...), so that load on this noisy machine hits all
    of them alike; round i's times of two functions are a pair."""
    for _ in range(warmup):
        for f in fns.values():
            f()
    times = {k: [] for k in fns}
    for _ in range(repeat):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: np.array(v) for k, v in times.items()}


def interleaved_times(fns: dict, repeat=15, warmup=1) -> dict:
    """Minimum wall time of each function over interleaved_runs. The minimum is the
    least disturbed run; ratios of minima are the figures reported."""
    return {k: float(v.min()) for k, v in interleaved_runs(fns, repeat, warmup).items()}


def markdown_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(out)


def write_results(filename: str, heading: str, parts) -> None:
    """Prints each (title, table) of `parts` and writes them all under `heading` to benchmarks/`filename`."""
    text = f"# {heading}\n\n"
    for title, table in parts:
        print(f"\n{title}\n{table}")
        text += f"## {title}\n\n{table}\n\n"
    with open(os.path.join(HERE, filename), "w") as f:
        f.write(text)


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


__all__ = ["SPOT", "framed_scene", "spot_mesh", "spot_scene", "fandisk_mesh", "fandisk_scene", "fd_steps", "fd_translation_gradient", "bare_embree", "our_rays_only", "scaled_bunny_scene", "bunny_scene", "best_time", "interleaved_runs", "interleaved_times", "markdown_table", "peak_rss_mb", "np"]
