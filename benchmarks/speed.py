"""Speed against an independent bare-Embree probe, and what each way of calling costs.

1. Forward and forward+backward (loss mean(img^2), gradient of the mesh's
   translation and rotation) as ratios to benchmarks/probe: a flat Embree 3
   scene of the same triangles, each pixel's spp samples traced as coherent
   rtcIntersect16 packets and one occlusion ray per lit hit, nothing else.
   Bunny x10, Spot (textured, smooth) and the fandisk CAD part, one point
   light, 16 spp, 64^2 to 1024^2. Goals: forward <= 1.5, forward+backward
   <= 2.5; terms="auto" <= 1.3x terms="interior" at 64^2 and <= 1.1x at 256^2.
2. A per-mesh gradient mask: the bunny before a wall, both in one (2, 3)
   translation tensor; the wall's row built without grad costs no backward work.
3. Small images: a batch of 16 poses or a list of 8 cameras at 64^2 against
   one 256^2 render (the same number of samples; goal >= 85% of its samples
   per second) and against Python loops.
4. Jacobians: the image's derivative along 6 pose directions in one pass
   (torchigd.jacobian) against one jvp (goal <= 2.5x).

Every figure is a ratio of minima of interleaved runs in this process.
Writes benchmarks/results_speed.md.
"""
import argparse
import os

import numpy as np
import torch

import torchigd
from common import (HERE, bare_embree, fandisk_scene, interleaved_times, markdown_table, scaled_bunny_scene,
                    spot_scene, write_results)

SPP = 16


def scenes(size):
    out = [("bunny x10", scaled_bunny_scene(size)), ("Spot, textured + smooth", spot_scene(size))]
    fandisk = fandisk_scene(size)
    if fandisk is not None:
        out.append(("fandisk", fandisk))
    return out


def forward_backward(mesh, cam, lights, terms):
    t = torch.zeros(3, requires_grad=True)
    w = torch.zeros(3, requires_grad=True)

    def run():
        img = torchigd.render(mesh, cam, {"translation": t, "rotation": w}, lights=lights, spp=SPP, terms=terms)
        img.square().mean().backward()
    return run


def probe_table(sizes, repeat):
    rows = []
    for size in sizes:
        for name, (mesh, cam, lights, _) in scenes(size):
            reps = max(3, repeat if size <= 256 else repeat // 3)
            t = interleaved_times({
                "probe": bare_embree(mesh, cam, lights, SPP),
                "fwd": lambda: torchigd.render(mesh, cam, {}, lights=lights, spp=SPP),
                "interior": forward_backward(mesh, cam, lights, "interior"),
                "auto": forward_backward(mesh, cam, lights, "auto"),
            }, reps)
            p = t["probe"]
            rows.append([f"{size}²", name, f"{p * 1e3:.1f}", f"{t['fwd'] / p:.2f}", f"{t['interior'] / p:.2f}",
                         f"{t['auto'] / p:.2f}", f"{t['auto'] / t['interior']:.2f}"])
            print(" | ".join(rows[-1]), flush=True)
    return markdown_table(["size", "mesh", "probe (ms)", "forward / probe", "fwd+bwd interior / probe",
                           "fwd+bwd auto / probe", "auto / interior"], rows)


def mask_table(repeat):
    import sys

    sys.path.insert(0, os.path.join(HERE, "..", "examples"))
    from pose_fit import wall_behind

    mesh, cam, lights, _ = scaled_bunny_scene(256)
    meshes = [mesh, wall_behind(mesh)]

    def run(wall_moves):
        def f():
            bunny = torch.zeros(3, requires_grad=True)
            wall = torch.zeros(3, requires_grad=wall_moves)
            t = torch.stack([bunny, wall])
            torchigd.render(meshes, cam, {"translation": t}, lights=lights, spp=SPP).square().mean().backward()
        return f

    t = interleaved_times({"both": run(True), "bunny": run(False),
                           "alone": forward_backward(mesh, cam, lights, "auto")}, repeat)
    rows = [["wall's row requires grad", f"{t['both'] * 1e3:.1f}", "1.00"],
            ["wall's row without grad (torch.stack of a grad row and a constant row)",
             f"{t['bunny'] * 1e3:.1f}", f"{t['bunny'] / t['both']:.2f}"]]
    return markdown_table(["bunny x10 before a wall, 256², fwd+bwd", "ms", "ratio"], rows)


def small_images_table(repeat):
    mesh, cam256, lights, _ = scaled_bunny_scene(256)
    _, cam64, _, desc = scaled_bunny_scene(64)
    T = torch.zeros(16, 1, 3)
    T[:, 0, 0] = torch.linspace(-0.5, 0.5, 16)
    cams8 = [torchigd.Camera.look_at(cam64.position + np.array([0.3 * k, 0, 0]), desc["target"], fov=30,
                                     width=64, height=64) for k in range(8)]
    t = interleaved_times({
        "one": lambda: torchigd.render(mesh, cam256, {}, lights=lights, spp=SPP),
        "batch": lambda: torchigd.render(mesh, cam64, {"translation": T}, lights=lights, spp=SPP),
        "batch loop": lambda: [torchigd.render(mesh, cam64, {"translation": T[b, 0]}, lights=lights, spp=SPP)
                               for b in range(16)],
        "views": lambda: torchigd.render(mesh, cams8, {}, lights=lights, spp=SPP),
        "views loop": lambda: [torchigd.render(mesh, c, {}, lights=lights, spp=SPP) for c in cams8],
        "probe 256": bare_embree(mesh, cam256, lights, SPP),
        "probe 64": bare_embree(mesh, cam64, lights, SPP),
    }, repeat)
    one = t["one"]
    rows = [["one 256² render", f"{one * 1e3:.1f}", "1.00", ""],
            ["B = 16 poses at 64², one call", f"{t['batch'] * 1e3:.1f}", f"{one / t['batch']:.2f}",
             f"{t['batch loop'] / t['batch']:.2f}"],
            ["B = 16 poses at 64², Python loop", f"{t['batch loop'] * 1e3:.1f}", f"{one / t['batch loop']:.2f}", ""],
            ["V = 8 cameras at 64², one call", f"{t['views'] * 1e3:.1f}", f"{0.5 * one / t['views']:.2f}",
             f"{t['views loop'] / t['views']:.2f}"],
            ["V = 8 cameras at 64², Python loop", f"{t['views loop'] * 1e3:.1f}", f"{0.5 * one / t['views loop']:.2f}",
             ""],
            ["bare Embree probe: one 256²", f"{t['probe 256'] * 1e3:.1f}", "", ""],
            ["bare Embree probe: one 64² (its own samples/s vs its 256²: the ceiling)", f"{t['probe 64'] * 1e3:.2f}",
             f"{t['probe 256'] / (16 * t['probe 64']):.2f}", ""]]
    return markdown_table(["forward, bunny x10, 16 spp", "ms", "samples/s vs one 256²", "speed-up over the loop"],
                          rows)


def jacobian_table(repeat):
    mesh, cam, lights, _ = scaled_bunny_scene(128)
    t0, w0 = torch.zeros(3), torch.zeros(3)

    def img(t, w):
        return torchigd.render(mesh, cam, {"translation": t, "rotation": w}, lights=lights, spp=SPP, terms="interior")

    d = torch.tensor([1.0, 0, 0])
    t = interleaved_times({
        "forward": lambda: img(t0, w0),
        "jvp": lambda: torch.func.jvp(img, (t0, w0), (d, torch.zeros(3))),
        "jacobian": lambda: torchigd.jacobian(img, [t0, w0]),
        "six jvps": lambda: [torch.func.jvp(img, (t0, w0), (e[:3], e[3:])) for e in torch.eye(6)],
    }, repeat)
    j = t["jvp"]
    rows = [["forward alone", f"{t['forward'] * 1e3:.1f}", f"{t['forward'] / j:.2f}"],
            ["one jvp (image and its derivative along one direction)", f"{j * 1e3:.1f}", "1.00"],
            ["torchigd.jacobian: 6 directions in one pass", f"{t['jacobian'] * 1e3:.1f}", f"**{t['jacobian'] / j:.2f}**"],
            ["6 separate jvps", f"{t['six jvps'] * 1e3:.1f}", f"{t['six jvps'] / j:.2f}"]]
    return markdown_table(["bunny x10, 128², 16 spp, translation + rotation", "ms", "ratio to one jvp"], rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 512, 1024])
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--quick", action="store_true", help="64² and 128² only, few repeats: a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.repeat = [64, 128], 3
    parts = [
        ("Forward and forward+backward against the bare-Embree probe (16 spp, one point light; goals: "
         "forward <= 1.5, fwd+bwd <= 2.5, auto/interior <= 1.3 at 64² and <= 1.1 at 256²)", probe_table(args.sizes, args.repeat)),
        ("Per-mesh gradient mask (goal: a static wall costs no backward work)", mask_table(args.repeat)),
        ("Small images in one call (goal >= 0.85 of one 256² render's samples per second)",
         small_images_table(args.repeat)),
        ("Jacobians in one pass (goal: K = 6 <= 2.5x one jvp)", jacobian_table(args.repeat)),
    ]
    write_results("results_speed.md", "Speed (2 cores; ratios of minima of interleaved runs in one process)", parts)


if __name__ == "__main__":
    main()
