"""Two builds of torchigd side by side in one process: is a change faster, and does it change any bit?

Separate processes on this shared machine differ by 10-15 %, so a few per cent
cannot be seen by timing one build after the other. This script builds the
commit --base in a scratch worktree, loads it beside the current tree's build
(pybind11 keeps their types apart: the base is compiled under another
internals id, and its package is loaded as torchigd_base), and then
 1. checks that images and translation/rotation gradients agree bit for bit
    (bunny and Spot, terms="auto", at 8 and 16 spp: the two packet layouts), and
    prints the largest difference if not;
 2. alternates the base, the current build and the bare-Embree probe, and prints
    per mesh and size the minima as ratios to the probe and the median of the
    per-repetition ratio current/base with its quartiles (pairing the runs
    cancels the machine's slow drifts); "boundary samples" is the boundary
    terms' planning and sampling alone (torchigd.explain).
A development tool: it prints and writes nothing. Example:
    python benchmarks/ab_builds.py --base HEAD~1 --sizes 64,256
"""
import argparse
import importlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

import torchigd
from common import HERE, fandisk_scene, scaled_bunny_scene, spot_scene

ROOT = os.path.dirname(HERE)


def build_base(rev: str, scratch: str) -> str:
    """Builds `rev` in a worktree under `scratch`; returns the directory holding package torchigd_base."""
    tree = os.path.join(scratch, "tree")
    subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", "-f", tree, rev], check=True,
                   capture_output=True)
    try:
        # the build splits CPPFLAGS like a shell: the backslashes keep the quotes of the string literal
        env = dict(os.environ, CPPFLAGS=r'-DPYBIND11_COMPILER_TYPE=\"_torchigd_base\"')
        done = subprocess.run([sys.executable, "setup.py", "build_ext", "--inplace", "-q"], cwd=tree, env=env,
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"building {rev} failed:\n{done.stderr[-3000:]}")
        pkgs = os.path.join(scratch, "pkgs")
        shutil.copytree(os.path.join(tree, "torchigd"), os.path.join(pkgs, "torchigd_base"))
    finally:
        subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", tree], capture_output=True)
    for name in os.listdir(os.path.join(pkgs, "torchigd_base")):
        if name.endswith(".py"):  # its custom ops under their own namespace
            path = os.path.join(pkgs, "torchigd_base", name)
            with open(path) as f:
                text = f.read()
            with open(path, "w") as f:
                f.write(re.sub(r'"torchigd::', '"torchigd_base::', text))
    return pkgs


def scene(pkg, name, size):
    """The speed benchmarks' bunny x10, Spot (textured, smooth) or fandisk, built with package `pkg`."""
    made = {"bunny": scaled_bunny_scene, "spot": spot_scene, "fandisk": fandisk_scene}[name](size, lib=pkg)
    if made is None:
        raise SystemExit(f"{name}: not available")
    return made[:3]


def render_and_grad(pkg, mesh, cam, lights, terms, spp=16, dtype=torch.float32, threads=None):
    t = torch.zeros(3, dtype=dtype, requires_grad=True)
    w = torch.zeros(3, dtype=dtype, requires_grad=True)
    img = pkg.render(mesh, cam, {"translation": t, "rotation": w}, lights=lights, spp=spp, terms=terms,
                     threads=threads)
    (img * torch.linspace(0, 1, img.numel(), dtype=img.dtype).reshape(img.shape)).sum().backward()
    return [img.detach().numpy(), t.grad.numpy(), w.grad.numpy()]


def check_bits(pkgs):
    # spp 8: packets of 16 pixels, one sample each; spp 16: a pixel's samples in one packet (the paths differ)
    for name in ("bunny", "spot"):
        for spp in (8, 16):
            outs = [render_and_grad(p, *scene(p, name, 48), "auto", spp=spp, dtype=torch.float64) for p in pkgs]
            diffs = [float(np.abs(a - b).max()) for a, b in zip(*outs)]
            same = all(np.array_equal(a, b) for a, b in zip(*outs))
            print(f"{name}, {spp} spp: image, translation and rotation gradients "
                  f"{'bit-identical' if same else 'differ by at most ' + ', '.join(f'{d:.3g}' for d in diffs)}")
        # forward mode: the image's Jacobian along 6 pose directions in one pass (the K-tangent kernel)
        jacs = [[j.numpy() for j in jacobian6(p, *scene(p, name, 48), torch.float64)] for p in pkgs]
        same = all(np.array_equal(a, b) for a, b in zip(*jacs))
        diff = max(float(np.abs(a - b).max()) for a, b in zip(*jacs))
        print(f"{name}, 16 spp: Jacobian (6 directions) {'bit-identical' if same else f'differs by at most {diff:.3g}'}")


def jacobian6(pkg, mesh, cam, lights, dtype=torch.float32):
    t, w = torch.zeros(3, dtype=dtype), torch.zeros(3, dtype=dtype)
    return pkg.jacobian(lambda t, w: pkg.render(mesh, cam, {"translation": t, "rotation": w}, lights=lights, spp=16,
                                                terms="interior"), [t, w])


def time_pair(pkgs, labels, name, size, reps, spp=16, threads=None):
    from probe import BareEmbree

    scenes = [scene(p, name, size) for p in pkgs]
    mesh0, cam0, lights0 = scenes[0]
    probe = BareEmbree(mesh0.vertices, mesh0.faces)
    runs = {"probe": lambda: probe.run(cam0, lights0[0].position, spp)}
    for label, pkg, (mesh, cam, lights) in zip(labels, pkgs, scenes):
        def fwd(pkg=pkg, mesh=mesh, cam=cam, lights=lights):
            with torch.no_grad():
                pkg.render(mesh, cam, {}, lights=lights, spp=spp, threads=threads)
        runs[(label, "forward")] = fwd
        for terms in ("interior", "auto"):
            runs[(label, "fwd+bwd " + terms)] = lambda pkg=pkg, s=(mesh, cam, lights), terms=terms: \
                render_and_grad(pkg, *s, terms, spp=spp, threads=threads)
        runs[(label, "jacobian K=6")] = lambda pkg=pkg, s=(mesh, cam, lights): jacobian6(pkg, *s)
        # the boundary terms' planning and sampling alone (explain traces every edge sample once)
        runs[(label, "boundary samples")] = lambda pkg=pkg, mesh=mesh, cam=cam, lights=lights: pkg.explain(
            mesh, cam, {"translation": torch.zeros(3, requires_grad=True)}, lights=lights, spp=spp, terms="auto",
            threads=threads)
    times = {k: [] for k in runs}
    for f in runs.values():  # warm-up
        f()
    for _ in range(reps):
        for k, f in runs.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    p = min(times["probe"])
    print(f"{size}² {name}, {spp} spp (probe {p * 1e3:.2f} ms)")
    for what in ("forward", "fwd+bwd interior", "fwd+bwd auto", "jacobian K=6", "boundary samples"):
        a, b = np.array(times[(labels[0], what)]), np.array(times[(labels[1], what)])
        q = np.percentile(b / a, [25, 50, 75])
        print(f"  {what:17s} / probe: {labels[0]} {a.min() / p:.3f}, {labels[1]} {b.min() / p:.3f};"
              f"  paired {labels[1]}/{labels[0]}: {q[1]:.3f} [{q[0]:.3f}, {q[2]:.3f}]")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True, help="the commit to compare against (e.g. HEAD~1)")
    ap.add_argument("--sizes", default="64,256")
    ap.add_argument("--meshes", default="bunny,spot", help="some of bunny, spot, fandisk")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel of the timed runs")
    ap.add_argument("--threads", type=int, default=None,
                    help="threads of the timed renders (default: all cores; 1 is the least noisy; the probe uses all)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        print(f"building {args.base} ...", flush=True)
        sys.path.insert(0, build_base(args.base, scratch))
        base = importlib.import_module("torchigd_base")
        pkgs, labels = [base, torchigd], ["base", "current"]
        check_bits(pkgs)
        for size in [int(s) for s in args.sizes.split(",")]:
            for name in args.meshes.split(","):
                time_pair(pkgs, labels, name, size, args.reps, args.spp, args.threads)


if __name__ == "__main__":
    main()
