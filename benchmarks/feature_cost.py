"""What appearance features and extra outputs cost (256², 16 spp, one point light).

1. Appearance: forward and forward+backward (loss mean(img^2), gradient of
   translation and rotation) for a flat constant-colour mesh against smooth
   normals, a texture (Spot's own, bilinear) or vertex colours (the bunny has
   no UVs) and both. Goal: textured + smooth <= 1.15x the flat constant cost.
2. Outputs: rgb alone against rgb + mask, + depth, + mask + depth, + normal,
   and every output; the loss sums mean(x^2) over the differentiable outputs.
   Goal: mask + depth together <= +15% on the forward+backward.

Ratios of minima of interleaved runs in this process. Writes
benchmarks/results_features.md.
"""
import argparse
import os

import numpy as np
import torch

import torchigd
from common import HERE, framed_scene, interleaved_times, markdown_table, scaled_bunny_scene, spot_mesh

SPP = 16
SIZE = 256


def timed(entries, repeat):
    """{name: (forward, forward+backward)} minimum times for (name, mesh, cam, lights[, outputs])
    entries, all runs interleaved."""
    fns = {}
    for name, mesh, cam, lights, *rest in entries:
        outputs = rest[0] if rest else None

        def fwd(mesh=mesh, cam=cam, lights=lights, outputs=outputs):
            torchigd.render(mesh, cam, {}, lights=lights, spp=SPP, outputs=outputs)

        def fb(mesh=mesh, cam=cam, lights=lights, outputs=outputs):
            t, w = torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)
            out = torchigd.render(mesh, cam, {"translation": t, "rotation": w}, lights=lights, spp=SPP,
                                  outputs=outputs)
            parts = out.values() if isinstance(out, dict) else [out]
            sum(x.square().mean() for x in parts if x.is_floating_point()).backward()
        fns[(name, "fwd")], fns[(name, "fb")] = fwd, fb
    t = interleaved_times(fns, repeat)
    return {name: (t[(name, "fwd")], t[(name, "fb")]) for name, *_ in entries}


def appearance_rows(repeat):
    rows = []
    spot_variants = [("flat, constant colour", dict(texture=False, smooth=False)),
                     ("smooth normals", dict(texture=False, smooth=True)),
                     ("texture", dict(texture=True, smooth=False)),
                     ("texture + smooth", dict(texture=True, smooth=True))]
    base = spot_mesh(False, False)
    cam, lights, _ = framed_scene(base, SIZE, direction=(0.9, 0.45, -1.4), light_direction=(-1.0, 1.5, -1.5))
    entries = [(n, spot_mesh(**kw), cam, lights) for n, kw in spot_variants]
    t = timed(entries, repeat)
    f0, b0 = t[spot_variants[0][0]]
    rows += [["Spot", n, f"{t[n][0] * 1e3:.1f}", f"{t[n][0] / f0:.2f}", f"{t[n][1] * 1e3:.1f}", f"{t[n][1] / b0:.2f}"]
             for n, _ in spot_variants]

    bunny, cam, lights, _ = scaled_bunny_scene(SIZE)
    colours = np.random.default_rng(0).uniform(0.3, 0.9, (len(bunny.vertices), 3))
    V, F = bunny.vertices, bunny.faces
    variants = [("flat, constant colour", bunny),
                ("smooth normals", torchigd.Mesh(V, F, albedo=(0.8, 0.75, 0.7), smooth=True)),
                ("vertex colours", torchigd.Mesh(V, F, vertex_colors=colours)),
                ("vertex colours + smooth", torchigd.Mesh(V, F, vertex_colors=colours, smooth=True))]
    t = timed([(n, m, cam, lights) for n, m in variants], repeat)
    f0, b0 = t[variants[0][0]]
    rows += [["bunny x10", n, f"{t[n][0] * 1e3:.1f}", f"{t[n][0] / f0:.2f}", f"{t[n][1] * 1e3:.1f}",
              f"{t[n][1] / b0:.2f}"] for n, _ in variants]
    return markdown_table(["mesh", "appearance", "forward (ms)", "ratio", "fwd+bwd (ms)", "ratio"], rows)


def output_rows(repeat):
    mesh, cam, lights, _ = scaled_bunny_scene(SIZE)
    sets = [("rgb",), ("rgb", "mask"), ("rgb", "depth"), ("rgb", "mask", "depth"), ("rgb", "normal"),
            ("rgb", "mask", "depth", "normal", "uv", "mesh_id", "face_id")]
    t = timed([(" + ".join(outs), mesh, cam, lights, outs) for outs in sets], repeat)
    f0, b0 = t["rgb"]
    rows = [[n, f"{f * 1e3:.1f}", f"{f / f0:.2f}", f"{b * 1e3:.1f}", f"{b / b0:.2f}"] for n, (f, b) in t.items()]
    return markdown_table(["outputs (bunny x10)", "forward (ms)", "ratio", "fwd+bwd (ms)", "ratio"], rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--quick", action="store_true", help="few repeats: a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.repeat = 2
    parts = [("Appearance (goal: texture + smooth <= 1.15x flat constant)", appearance_rows(args.repeat)),
             ("Outputs (goal: rgb + mask + depth <= 1.15x rgb on the forward+backward)", output_rows(args.repeat))]
    text = f"# Cost of appearance features and outputs ({SIZE}², {SPP} spp, one point light, 2 cores)\n\n"
    for title, table in parts:
        print(f"\n{title}\n{table}", flush=True)
        text += f"## {title}\n\n{table}\n\n"
    with open(os.path.join(HERE, "results_features.md"), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
