"""Forward render time as a ratio to the bare Embree cost of the same rays.

The bare run traces exactly the primary rays of the render (same samples,
same packets) and the shadow rays from their hits, with no shading or
splatting, through the same extension in the same process. Goal: <= 1.5x.
"""
import argparse
import os

import torch

import torchigd
from common import HERE, bare_embree, bunny_scene, interleaved_times


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="fewer repeats, for a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.repeat = 5
    mesh, cam, lights = bunny_scene(args.size)
    bare = bare_embree(mesh, cam, lights, args.spp)
    rays = bare()
    t = interleaved_times({
        "bare": bare,
        "fwd": lambda: torchigd.render(mesh, cam, {"translation": torch.zeros(3)}, lights=lights, spp=args.spp),
    }, args.repeat)
    t_bare, t_fwd = t["bare"], t["fwd"]
    print(f"bunny {args.size}x{args.size}, {args.spp} spp, 1 light: {rays / 1e6:.2f} M rays (primary + shadow)")
    print(f"bare Embree     {t_bare * 1e3:8.1f} ms   {rays / t_bare / 1e6:6.1f} Mrays/s")
    print(f"torchigd render {t_fwd * 1e3:8.1f} ms   ratio {t_fwd / t_bare:.2f}x (goal <= 1.5x)")
    with open(os.path.join(HERE, "results_forward.md"), "w") as f:
        f.write(f"# Forward render vs bare Embree (bunny {args.size}x{args.size}, {args.spp} spp, 1 light)\n\n"
                f"| | time (ms) | ratio |\n|---|---|---|\n"
                f"| bare Embree: the same {rays / 1e6:.2f} M primary + shadow rays | {t_bare * 1e3:.1f} | 1.00 |\n"
                f"| torchigd.render | {t_fwd * 1e3:.1f} | **{t_fwd / t_bare:.2f}** (goal <= 1.5) |\n\n"
                "Minimum of interleaved runs in one process (2 cores).\n")
    return t_fwd / t_bare


if __name__ == "__main__":
    main()
