"""The bunny moving up: our interior gradient image dI/dt_y next to central
finite differences and their difference, in the seed note's colours (grey 0,
pink positive, dark blue negative; one scale for all three panels).

Writes out/gradient_image.png (the three panels) and out/gradient_{ours,fd,diff}.exr,
and prints the relative L1 error (raw and after 3x3 smoothing).
"""
import argparse
import os
import time

import numpy as np
import torch

import torchigd
from torchigd.finite_differences import box3, image_fd, rel_l1

from render_bunny import bunny_scene


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=256, help="samples per pixel of our gradient image")
    ap.add_argument("--fd-spp", type=int, default=1024, help="samples per pixel of each finite-difference render")
    ap.add_argument("--out", default="out")
    args = ap.parse_args()
    mesh, cam, lights = bunny_scene(args.size)
    lo, hi = mesh.bounds()
    distance = 2.2 * float(np.linalg.norm(hi - lo))
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    zero = {"translation": torch.zeros(3, dtype=torch.float64)}

    t0 = time.perf_counter()
    ours = torchigd.gradient_image(mesh, cam, zero, direction=up, lights=lights, spp=args.spp).numpy()
    t_ours = time.perf_counter() - t0
    h = 0.5 * distance / cam.fx  # half a pixel of image motion
    t0 = time.perf_counter()
    fd = image_fd(mesh, cam, lights, "translation", up, h, spp=args.fd_spp, seeds=range(2))
    t_fd = time.perf_counter() - t0
    diff = ours - fd

    scale = float(np.percentile(np.abs(fd.mean(axis=2)), 99.5)) or 1.0
    panels = [torchigd.io.signed_colormap(x, scale) for x in (ours, fd, diff)]
    gap = np.ones((args.size, 4, 3))
    strip = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
    os.makedirs(args.out, exist_ok=True)
    from PIL import Image

    Image.fromarray(np.round(strip * 255).astype(np.uint8)).save(os.path.join(args.out, "gradient_image.png"))
    for name, img in (("ours", ours), ("fd", fd), ("diff", diff)):
        torchigd.io.write_exr(os.path.join(args.out, f"gradient_{name}.exr"), img)
    print(f"interior gradient image: {t_ours:.2f} s at {args.spp} spp; finite differences: {t_fd:.2f} s")
    print(f"relative L1 error: {rel_l1(ours, fd):.3f} raw, {rel_l1(box3(ours), box3(fd)):.3f} after 3x3 smoothing")
    print(f"wrote {args.out}/gradient_image.png (ours | finite differences | difference), "
          f"{args.out}/gradient_{{ours,fd,diff}}.exr")


if __name__ == "__main__":
    main()
