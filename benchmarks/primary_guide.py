"""The primary boundary term's guide (csrc/depth_guide.h): what it saves and what it costs in noise.

Silhouette edges near which no camera sample hit anything deeper than the edge
(edges hidden by nearer surfaces, or with background behind them) get
_op.PRIMARY_GUIDE_FLOOR of their share of the primary samples; 1 turns the
guide off. Both settings run in this process, interleaved:

1. Samples: primary samples drawn and kept (torchigd.explain).
2. Time: forward+backward with terms="primary" and "auto" against "interior"
   (the boundary part is the difference), 1 thread (the least noisy); medians
   over rounds of the differences and ratios within a round.
3. Noise: the primary term's own contribution to the gradient of mean(img^2)
   (terms="primary" minus terms="interior" at the same seed: the interior
   samples are the same, so the difference is the boundary part alone), over
   seeds: its mean (the guide must not move it: both columns estimate the same
   value) and its standard deviation, relative to the mean's norm.
   "noise x time" is variance times the boundary part's time, guided over
   unguided: below 1, the guide gives less error per second.

Scenes: bunny x10, Spot and fandisk (the speed benchmarks' framing) and the
bunny before a wall (most of its silhouette has a surface behind it), at 64²:
views of more than 96² pixels get no guide (csrc/integrator.cpp, kGuideMaxPixels:
with it, 128² and 256² measured no gain in time and more noise on the bunny).
Writes benchmarks/results_primary_guide.md.
"""
import argparse
import os
import sys

import numpy as np
import torch

import torchigd
from common import HERE, fandisk_scene, interleaved_runs, markdown_table, scaled_bunny_scene, spot_scene
from torchigd import _op

sys.path.insert(0, os.path.join(HERE, "..", "examples"))
import scenes as test_scenes  # noqa: E402

SPP = 16
FLOORS = (1.0, _op.PRIMARY_GUIDE_FLOOR)


def with_floor(floor, fn):
    def run():
        old = _op.PRIMARY_GUIDE_FLOOR
        _op.PRIMARY_GUIDE_FLOOR = floor
        _op._kept_settings.cache_clear()
        try:
            return fn()
        finally:
            _op.PRIMARY_GUIDE_FLOOR = old
            _op._kept_settings.cache_clear()
    return run


def gradient(meshes, cam, lights, terms, seed=0):
    n = len(meshes) if isinstance(meshes, list) else 1
    shape = (n, 3) if n > 1 else (3,)
    t = torch.zeros(shape, dtype=torch.float64, requires_grad=True)
    w = torch.zeros(shape, dtype=torch.float64, requires_grad=True)
    img = torchigd.render(meshes, cam, {"translation": t, "rotation": w}, lights=lights, spp=SPP, terms=terms,
                          seed=seed, threads=1)
    img.square().mean().backward()
    return torch.cat([t.grad.reshape(-1)[:3], w.grad.reshape(-1)[:3]]).numpy()  # the moving mesh: the first


def scene_list(sizes):
    out = []
    for size in sizes:
        for name, make in (("bunny x10", scaled_bunny_scene), ("Spot", spot_scene), ("fandisk", fandisk_scene)):
            sc = make(size)
            if sc is not None:
                out.append((f"{size}² {name}", sc[0], sc[1], sc[2]))
        wall = test_scenes.bunny_wall(size)
        out.append((f"{size}² bunny before a wall", wall.meshes, wall.cam, wall.lights))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64])
    ap.add_argument("--seeds", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=31)
    ap.add_argument("--quick", action="store_true", help="64² only, few seeds and repeats: a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.seeds, args.repeat = [64], 6, 3
    rows_s, rows_t, rows_n = [], [], []
    for label, meshes, cam, lights in scene_list(args.sizes):
        n = len(meshes) if isinstance(meshes, list) else 1
        p = {"translation": torch.zeros((n, 3) if n > 1 else (3,), requires_grad=True)}
        e = [with_floor(f, lambda: torchigd.explain(meshes, cam, p, lights=lights, spp=SPP, terms="primary").edges)()
             for f in FLOORS]
        rows_s.append([label, str(e[0]["primary_edges"])] + [f"{x['primary_samples']} / {x['primary_kept']}" for x in e])
        fns = {"interior": lambda: gradient(meshes, cam, lights, "interior")}
        for f in FLOORS:
            for terms in ("primary", "auto"):
                fns[(f, terms)] = with_floor(f, lambda terms=terms: gradient(meshes, cam, lights, terms))
        t = interleaved_runs(fns, args.repeat)  # paired: medians of differences and ratios within a round
        i = float(np.median(t["interior"]))
        bound = [float(np.median(t[(f, "primary")] - t["interior"])) for f in FLOORS]
        rows_t.append([label, f"{i * 1e3:.1f}"] + [f"+{b * 1e3:.2f}" for b in bound] +
                      [f"{np.median(t[(f, 'auto')] / t['interior']):.3f}" for f in FLOORS])
        parts = []
        for f in FLOORS:
            run = with_floor(f, lambda: np.array([gradient(meshes, cam, lights, "primary", s) -
                                                   gradient(meshes, cam, lights, "interior", s)
                                                   for s in range(args.seeds)]))
            parts.append(run())
        ref = np.linalg.norm(parts[0].mean(0))
        mean_gap = np.linalg.norm(parts[1].mean(0) - parts[0].mean(0))
        se_gap = np.sqrt(sum(x.var(0, ddof=1).sum() / len(x) for x in parts))
        sd = [np.sqrt(x.var(0, ddof=1).sum()) for x in parts]
        score = (sd[1] ** 2 * max(bound[1], 1e-6)) / (sd[0] ** 2 * max(bound[0], 1e-6))
        rows_n.append([label, f"{ref:.3g}", f"{mean_gap / ref:.3f} ({mean_gap / se_gap:.1f} SE)",
                       f"{sd[0] / ref:.3f}", f"{sd[1] / ref:.3f}", f"{score:.2f}"])
        print(" | ".join(rows_s[-1]), "||", " | ".join(rows_t[-1]), "||", " | ".join(rows_n[-1]), flush=True)
    g = FLOORS[1]
    text = "# The primary term's guide (csrc/depth_guide.h)\n\n"
    text += f"16 spp, edge_spp 4; unguided = floor 1, guided = floor {g}.\n\n## Samples (explain)\n\n"
    text += markdown_table(["scene", "silhouette edges", "unguided: samples / kept", "guided: samples / kept"],
                           rows_s)
    text += "\n\n## Time, forward+backward, 1 thread (medians of paired runs)\n\n"
    text += markdown_table(["scene", "interior ms", "primary term: unguided ms", "guided ms",
                            "auto / interior, unguided", "guided"], rows_t)
    text += (f"\n\n## Noise of the primary term's part of the gradient ({args.seeds} seeds; translation and "
             "rotation of the moving mesh)\n\n")
    text += markdown_table(["scene", "|mean| (unguided)", "guided - unguided mean, relative", "sd / |mean|, unguided",
                            "guided", "noise x time, guided / unguided"], rows_n)
    with open(os.path.join(HERE, "results_primary_guide.md"), "w") as f:
        f.write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
