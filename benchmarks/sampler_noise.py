"""Noise per second of the two pixel samplers (render(..., sampler=...)):
"lattice" (a randomly shifted rank-1 lattice; the default until it was
measured here) and "mirrored" (the default: lattice points with their three
reflections about the pixel centre).

Both place the same number of samples and trace the same rays, so equal spp is
equal wall time (measured, printed as a ratio). For spp 4, 16 and 64 the
script reports, against finite differences of independent lattice renders at
1024 spp (the reference does not use the sampler it judges):
  - the loss gradient d(sum w*I)/dt_y, RMS relative error over seeds, and its
    standard deviation over seeds alone (the noise, without the ~1 % by which
    terms="auto" and the reference differ on the bunny whatever the sampler);
  - the gradient image dI/dt_y (forward mode), relative L1, raw and 3x3-smoothed;
  - the image itself, relative L1 against a 1024-spp render (the forward's noise).
On the bunny (terms="auto": occlusion and shadow boundary terms, whose noise
the sampler does not touch) and on a convex ellipsoid lit from the camera
(the interior term is the whole derivative). Writes results_sampler.md.
"""
import argparse
import os

import numpy as np
import torch

import torchigd
from torchigd.finite_differences import box3, image_fd, rel_l1, scalar_fd

from common import HERE, interleaved_times, markdown_table
from gradient_cost import named_scene, smooth_weight

F64 = torch.float64
SAMPLERS = ("lattice", "mirrored")


def run_scene(name, args):
    mesh, cam, lights, distance = named_scene(name, args.size)
    h = 0.5 * distance / cam.fx  # half a pixel of image motion
    w = smooth_weight(args.size)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    zero = {"translation": torch.zeros(3, dtype=F64)}

    def loss_grad(spp, seed, sampler):
        t = torch.zeros(3, dtype=F64, requires_grad=True)
        (torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=spp, seed=seed, sampler=sampler)
         * w).sum().backward()
        return float(t.grad[1])

    ref = scalar_fd(mesh, cam, lights, "translation", up, h, w, spp=args.ref_spp,
                    seeds=range(100, 100 + args.ref_seeds)).mean()
    ref_image = image_fd(mesh, cam, lights, "translation", up, h, spp=args.ref_spp, seeds=range(2))
    ref_render = torchigd.render(mesh, cam, zero, lights=lights, spp=args.ref_spp, seed=7).numpy()

    rows, ratios = [], []
    for spp in (4, 16, 64):
        t = interleaved_times({s: (lambda s=s: loss_grad(spp, 0, s)) for s in SAMPLERS}, repeat=3 if spp >= 64 else 5)
        err = {}
        for sampler in SAMPLERS:
            g = np.array([loss_grad(spp, seed, sampler) for seed in range(args.seeds)])
            gi = [torchigd.gradient_image(mesh, cam, zero, direction=up, lights=lights, spp=spp, seed=seed,
                                          sampler=sampler).numpy() for seed in range(2)]
            im = [torchigd.render(mesh, cam, zero, lights=lights, spp=spp, seed=seed, sampler=sampler).numpy()
                  for seed in range(2)]
            err[sampler] = (float(np.sqrt(np.mean((g - ref) ** 2)) / abs(ref)), float(g.std(ddof=1) / abs(ref)),
                            np.mean([rel_l1(x, ref_image) for x in gi]),
                            np.mean([rel_l1(box3(x), box3(ref_image)) for x in gi]),
                            np.mean([rel_l1(x, ref_render) for x in im]))
            rows.append([spp, sampler, f"{t[sampler] * 1e3:.1f}"] + [f"{e:.4f}" for e in err[sampler]])
            print(name, rows[-1], flush=True)
        r = [err["mirrored"][i] / err["lattice"][i] for i in range(5)]
        ratios.append([spp, f"{t['mirrored'] / t['lattice']:.2f}"] + [f"**{x:.2f}**" for x in r])
    header = ["spp", "sampler", "fwd+bwd ms", "loss-gradient rel. error (RMS)", "its noise (std over seeds)",
              "gradient image rel. L1", "3x3-smoothed", "image rel. L1"]
    header_r = ["spp", "time", "loss gradient", "its noise", "gradient image", "3x3-smoothed", "image"]
    return "\n".join([
        f"## {name} {args.size}x{args.size}, 1 light, Gaussian filter, terms='auto'",
        "",
        f"Reference: central differences of lattice renders, {args.ref_spp} spp, {args.ref_seeds} seeds (loss) "
        f"and 2 seeds (image), step half a pixel; loss-gradient errors over {args.seeds} seeds.",
        "",
        markdown_table(header, rows),
        "",
        "Mirrored / lattice at equal spp (equal rays; error ratios below 1: less noise in the same time):",
        "",
        markdown_table(header_r, ratios),
    ])


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--ref-seeds", type=int, default=4)
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--quick", action="store_true", help="smaller images and reference, for a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.size, args.ref_spp, args.ref_seeds, args.seeds = 64, 256, 2, 3
    md = "\n\n".join(run_scene(name, args) for name in ("bunny", "ellipsoid"))
    with open(os.path.join(HERE, "results_sampler.md"), "w") as f:
        f.write(md + "\n")
    print(md)


if __name__ == "__main__":
    main()
