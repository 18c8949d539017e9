"""What the boundary terms cost and what they buy, beside Mitsuba 3.

Scenes (examples/scenes.py with smooth-shaded meshes in both renderers,
256x256, 16 spp, Gaussian filter; Mitsuba with sample_border False): the bunny in
front of a lit wall and a sphere above a floor with its shadow (both need
boundary terms), and two black-background scenes (a sphere alone, where
terms="auto" must cost nothing extra, and the bunny alone, which occludes
and shadows itself). Loss mean(img^2), gradient with respect to the moving
mesh's translation.

- Cost: the backward alone of each term choice (the boundary terms live
  there; the forward is the same for all), as ratios to the interior-only
  backward, and the forward+backward ratio of terms="auto" (interleaved
  runs in one process, minimum of 30: this machine's timings spread by
  +-30%, and minima by about 5%); and the boundary terms' own work timed
  alone, which is what auto adds.
- Speed against accuracy: the relative error of the 3-vector gradient (RMS
  over seeds) against central finite differences of torchigd renders at
  1024 spp, for terms="auto" with edge_spp 1..64, and for Mitsuba 3.9.1 direct_projective with
  sppc=16 and its primary (sppp) and indirect/shadow (sppi) terms.

Writes benchmarks/results_boundary.md and benchmarks/boundary_time_vs_error.png.
"""
import argparse
import os
import sys

import numpy as np
import torch

import torchigd
from common import HERE, fd_steps, fd_translation_gradient, interleaved_times, markdown_table
from mitsuba_scene import MitsubaScene, available

sys.path.insert(0, os.path.join(HERE, "..", "examples"))
import scenes  # noqa: E402

F64 = torch.float64
SPP = 16
CONFIGS = ["interior", "primary", "shadow", "all", "auto"]


def black_scene(mesh, name, size):
    cam = scenes._camera(size)
    return scenes.Scene(name, [mesh], cam, [torchigd.PointLight((0.8, 1.2, 2.0), 6.0)], "translation",
                        torch.tensor([1.0, 0, 0], dtype=F64), 0.0)


def smoothed(sc):
    """The scene with smooth-shaded (vertex-normal) meshes, in both renderers: Mitsuba's projective
    term cannot sample the brightness jumps between visible flat faces, so flat meshes would judge
    that, not the silhouettes and shadows compared here."""
    import dataclasses

    meshes = [torchigd.Mesh(m.vertices, m.faces, albedo=m.albedo, smooth=True) for m in sc.meshes]
    return dataclasses.replace(sc, meshes=meshes)


def scene_list(size):
    return [(name, smoothed(sc)) for name, sc in _scenes(size)]


def _scenes(size):
    return [
        ("bunny before a lit wall", scenes.bunny_wall(size)),
        ("sphere above a floor", scenes.sphere_floor(size)),
        ("sphere alone, black background", black_scene(scenes.sphere(0.3), "sphere", size)),
        ("bunny alone, black background", black_scene(scenes.unit_bunny(), "bunny", size)),
    ]


class Ours:
    def __init__(self, sc, spp, terms, edge_spp=4.0):
        self.sc, self.spp, self.terms, self.edge_spp = sc, spp, terms, edge_spp
        self.n = len(sc.meshes)
        self.name = f"torchigd terms={terms}" + (f", edge_spp={edge_spp:g}" if terms != "interior" else "")

    def forward(self, seed=0):
        torchigd.render(self.sc.meshes, self.sc.cam, {"translation": torch.zeros(self.n, 3, dtype=F64)},
                        lights=self.sc.lights, spp=self.spp, seed=seed)

    def backward_only(self):
        """A callable that runs the backward of one render again (the graph is kept between calls)."""
        t = torch.zeros(self.n, 3, dtype=F64, requires_grad=True)
        loss = torchigd.render(self.sc.meshes, self.sc.cam, {"translation": t}, lights=self.sc.lights, spp=self.spp,
                               terms=self.terms, edge_spp=self.edge_spp).square().mean()
        return lambda: loss.backward(retain_graph=True)

    def loss_and_grad(self, seed=0):
        t = torch.zeros(self.n, 3, dtype=F64, requires_grad=True)
        img = torchigd.render(self.sc.meshes, self.sc.cam, {"translation": t}, lights=self.sc.lights, spp=self.spp,
                              seed=seed, terms=self.terms, edge_spp=self.edge_spp)
        loss = img.square().mean()
        loss.backward()
        return float(loss.detach()), t.grad[0].numpy().copy()


class Mitsuba:
    def __init__(self, sc, size, spp, sppp, sppi):
        self.name = f"Mitsuba 3 sppp={sppp}, sppi={sppi}"
        cam = sc.cam
        meshes = [dict(vertices=m.vertices, faces=m.faces, albedo=m.albedo, smooth=True) for m in sc.meshes]
        lights = [(np.asarray(li.position), float(np.mean(li.intensity))) for li in sc.lights]
        eye, forward = np.asarray(cam.position), np.asarray(cam.rotation)[:, 2]  # OpenCV: z looks forward
        fov = float(np.degrees(2 * np.arctan(cam.width / (2 * cam.fx))))
        self.m = MitsubaScene(meshes, eye, eye + forward, fov, size, lights, 0, spp, sppp, sppi)
        self.m.loss_and_grad(0)  # compile

    def loss_and_grad(self, seed=0):
        return self.m.loss_and_grad(seed)


def edge_work_ms(sc, terms, repeat=30):
    """Time of planning and tracing the boundary-term samples alone, the translations differentiated
    (torchigd.explain's edge count runs exactly that work)."""
    from torchigd import _op
    from torchigd.params import resolve
    from torchigd.rendering import _cameras, _config

    cams, _ = _cameras(sc.cam)
    r = resolve({"translation": torch.zeros(len(sc.meshes), 3, dtype=F64)}, sc.meshes, sc.lights, cams)
    config = _config(sc.meshes, sc.lights, cams, ("rgb",), SPP, "gaussian", None, terms, 4.0, r.dtype, r.mesh_grad)
    needs = [k == "t" for k in _op.TENSORS] + [False] * (2 * len(sc.meshes))
    call = _op._Call(config, 0, r.tensors, r.textures, r.vertex_colors, needs=needs)
    bvhs, settings, arrays, looks = call.bvhs(), call.settings(True), call.arrays(), call.looks()
    return 1e3 * interleaved_times({"e": lambda: _op._tracer().edge_counts(bvhs, settings, arrays, looks)},
                                   repeat=repeat)["e"]


def grad_error(system, ref, seeds):
    errs = [np.linalg.norm(system.loss_and_grad(s)[1] - ref) / np.linalg.norm(ref) for s in seeds]
    return float(np.sqrt(np.mean(np.square(errs))))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="64x64, fewer seeds: a smoke run")
    args = ap.parse_args()
    size = 64 if args.quick else 256
    seeds = range(2) if args.quick else range(4)
    ref_spp = 256 if args.quick else 1024
    why_not = available()
    lines, curves = [], {}

    def say(s=""):
        print(s, flush=True)
        lines.append(s)

    say(f"## Cost of each term: backward time, {size}x{size}, {SPP} spp, edge_spp=4")
    say()
    cost_rows = []
    for name, sc in scene_list(size):
        systems = {c: Ours(sc, SPP, c) for c in CONFIGS}
        fns = {"forward": systems["interior"].forward, **{c: s.backward_only() for c, s in systems.items()}}
        t = interleaved_times(fns, repeat=5 if args.quick else 30)
        chosen = torchigd.explain(sc.meshes, sc.cam, {"translation": torch.zeros(len(sc.meshes), 3)}, lights=sc.lights, wrt="translation")
        auto_total = (t["forward"] + t["auto"]) / (t["forward"] + t["interior"])
        edge_all, edge_auto = edge_work_ms(sc, "all"), edge_work_ms(sc, "auto")
        share = edge_auto * 1e-3 / (t["forward"] + t["interior"])
        cost_rows.append([name, f"{t['forward'] * 1e3:.1f}", f"{t['interior'] * 1e3:.1f}"]
                         + [f"{t[c] / t['interior']:.2f}" for c in CONFIGS[1:]]
                         + [f"{auto_total:.3f}", f"{edge_all:.2f} / {edge_auto:.2f}", f"+{share:.1%}",
                            ", ".join(chosen.terms[1:]) or "-"])
        print(cost_rows[-1], flush=True)
    say(markdown_table(["scene", "forward ms", "backward ms, interior", "backward: primary / interior",
                        "shadow / interior", "all / interior", "auto / interior", "fwd+bwd: auto / interior",
                        "edge sampling ms: all / auto", "auto's edge work / interior fwd+bwd", "auto chose"],
                       cost_rows))
    say()
    say("The image is the same for every choice (the boundary terms live in the backward only). "
        "Goal: auto within 5% of interior (fwd+bwd) on black-background scenes that need no term. Where auto "
        "chooses no term it runs the interior code path itself (tests/test_boundary_terms.py checks the "
        "gradients are bit-identical), so its ratio there is this machine's timing noise. 'edge sampling ms' "
        "is the boundary terms' own work timed alone (contour edges, their samples and rays), for terms='all' and "
        "for what auto chose; the next column is that work as a share of the interior forward+backward: the "
        "noise-free estimate of what auto adds.")

    for name, sc in scene_list(size)[:2] + scene_list(size)[3:]:
        distance = 2.4
        ref, se = fd_translation_gradient(sc.meshes, sc.cam, sc.lights, 0, fd_steps(sc.cam, distance), ref_spp,
                                          range(100, 100 + (2 if args.quick else 3)), n_meshes=len(sc.meshes))
        say()
        say(f"## {name}: gradient error against time ({size}x{size}, {SPP} spp)")
        say()
        say(f"Finite-difference reference ({ref_spp} spp): {np.array2string(ref, precision=5)}, "
            f"standard error {np.array2string(se, precision=5)}")
        systems = [Ours(sc, SPP, "interior")] + [Ours(sc, SPP, "auto", e) for e in (1, 4, 16, 64)]
        if why_not is None:
            systems += [Mitsuba(sc, size, SPP, 0, 0), Mitsuba(sc, size, SPP, SPP, 0), Mitsuba(sc, size, SPP, SPP, SPP)]
        times = interleaved_times({s.name: s.loss_and_grad for s in systems}, repeat=3)
        rows = []
        for s in systems:
            err = grad_error(s, ref, seeds)
            rows.append([s.name, f"{times[s.name] * 1e3:.1f}", f"{err:.3f}"])
            curves.setdefault(name, []).append((s.name, times[s.name], err))
            print(rows[-1], flush=True)
        say()
        say(markdown_table(["system", "fwd+bwd ms", "relative gradient error (RMS over seeds)"], rows))
    if why_not:
        say()
        say(f"Mitsuba not run: {why_not} (TORCHIGD_BENCH=1 bash scripts/setup.sh installs it)")

    with open(os.path.join(HERE, "results_boundary.md"), "w") as f:
        f.write("# Boundary terms: cost and accuracy\n\n" + "\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 4))
    for ax, (name, pts) in zip(np.atleast_1d(axes), curves.items()):
        for label, t_, e_ in pts:
            marker = "s" if label.startswith("Mitsuba") else ("x" if "interior" in label else "o")
            ax.loglog(t_ * 1e3, max(e_, 1e-4), marker, label=label)
        ax.set(xlabel="forward+backward ms", ylabel="relative gradient error", title=name)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "boundary_time_vs_error.png"), dpi=100)


if __name__ == "__main__":
    main()
