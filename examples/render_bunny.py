"""Renders the bundled Stanford bunny to out/bunny.png and out/bunny.exr."""
import argparse
import os
import time

import numpy as np
import torch

import torchigd

HERE = os.path.dirname(os.path.abspath(__file__))


def bunny_scene(size=256):
    """The bundled bunny, a camera in front of it and one point light."""
    mesh = torchigd.Mesh.load(os.path.join(HERE, "data", "bunny.obj"), albedo=(0.8, 0.75, 0.7))
    lo, hi = mesh.bounds()
    centre, diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cam = torchigd.Camera.look_at(eye=centre + np.array([0.0, 0.0, 2.2 * diag]), target=centre, fov=30.0,
                                  width=size, height=size)
    light = torchigd.PointLight(position=centre + diag * np.array([1.0, 2.0, 3.0]), intensity=20.0 * diag**2)
    return mesh, cam, [light]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--out", default="out")
    args = ap.parse_args()
    mesh, cam, lights = bunny_scene(args.size)
    t0 = time.perf_counter()
    img = torchigd.render(mesh, cam, {"translation": torch.zeros(3)}, lights=lights, spp=args.spp)
    dt = time.perf_counter() - t0
    torchigd.io.write_png(os.path.join(args.out, "bunny.png"), img)
    torchigd.io.write_exr(os.path.join(args.out, "bunny.exr"), img)
    print(f"rendered {args.size}x{args.size} at {args.spp} spp in {dt:.3f} s -> {args.out}/bunny.png, {args.out}/bunny.exr")


if __name__ == "__main__":
    main()
