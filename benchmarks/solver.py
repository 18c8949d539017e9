"""Levenberg-Marquardt (torchigd.optim) against Adam on pose fits, in one run.

Cases:
- camera: a held-out asymmetric convex polytope (40 random points' hull),
  one 64² view, the camera off by 7.5% of its distance and 4 degrees: a
  sideways shift and a turn look alike, the ill-conditioned case;
- bunny and Spot (textured, smooth, three lights) object poses from 30
  degrees and 20% of the size, 128² (examples/pose_fit.py's scenes).

LM: 30 steps, Gaussian-blur pyramid (3 levels for the camera, 4 for objects),
16 spp. Adam: lr 0.02 (0.05 for the camera) with cosine decay, 16 spp, 300
iterations (1500 for the camera, so that it reaches the fixed error). Reported: the errors after the budget, and the wall time until
a fixed error is first reached (translation <= 0.5% of the distance or the
size, rotation <= 0.1 degree for the camera and <= 0.5 degree for objects).
Both solvers run after a warm-up (the process's first forward-mode Jacobian
costs torch about 1 s once). Writes benchmarks/results_solver.md and benchmarks/solver_convergence.png.
"""
import argparse
import math
import os
import sys
import time

import numpy as np
import torch
import trimesh

import torchigd
from common import HERE, markdown_table
from torchigd.optim import LevenbergMarquardt

sys.path.insert(0, os.path.join(HERE, "..", "examples"))
import pose_fit  # noqa: E402

F64 = torch.float64


def camera_case(solver, iters):
    """History rows (time, translation error / distance, rotation error deg) of the camera fit."""
    rng = np.random.default_rng(7)
    hull = trimesh.convex.convex_hull(rng.normal(size=(40, 3)) * [1.0, 0.7, 0.5])
    mesh = torchigd.Mesh(hull.vertices, hull.faces, albedo=(0.8, 0.7, 0.6))
    dist = 5.0
    cam = torchigd.Camera.look_at((0.5, 0.8, dist), (0, 0, 0), fov=30, width=64, height=64)
    lights = [torchigd.PointLight((3, 4, 5), 60.0), torchigd.AmbientLight(0.05)]
    target = torchigd.render(mesh, cam, {}, lights=lights, spp=256, seed=999).double()
    d = rng.normal(size=3)
    axis = rng.normal(size=3)
    ct = torch.tensor(0.075 * dist * d / np.linalg.norm(d))
    cr = torch.tensor(math.radians(4) * axis / np.linalg.norm(axis))

    def image(ct, cr, seed):
        return torchigd.render(mesh, cam, {"camera_translation": ct, "camera_rotation": cr}, lights=lights,
                               spp=16, seed=seed)

    rows, t0 = [], time.perf_counter()
    if solver == "lm":
        opt = LevenbergMarquardt([ct, cr], pyramid=3)
        for it in range(iters):
            opt.step(lambda a, b: image(a, b, it) - target)
            rows.append((time.perf_counter() - t0, float(ct.norm()) / dist, math.degrees(float(cr.norm()))))
    else:
        ct.requires_grad_(True)
        cr.requires_grad_(True)
        opt = torch.optim.Adam([ct, cr], lr=0.05)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters, 0.005)
        for it in range(iters):
            opt.zero_grad()
            (image(ct, cr, it) - target).square().sum().backward()
            opt.step()
            sched.step()
            rows.append((time.perf_counter() - t0, float(ct.detach().norm()) / dist,
                         math.degrees(float(cr.detach().norm()))))
    return np.array(rows)


def object_case(spot, solver, iters, size):
    argv = ["--solver", solver, "--iters", str(iters), "--size", str(size), "--degrees", "30", "--quiet"]
    res = pose_fit.fit(pose_fit.parse_args(argv + (["--spot"] if spot else [])))
    h = res["history"]  # loss, t_err, r_err, time
    return np.stack([h[:, 3], h[:, 1], h[:, 2]], 1)


def warm_up():
    """torch's one-time set-up of a process's first forward-mode Jacobian through a custom
    autograd.Function (about 1 s, functorch's) and first backward, outside the timings."""
    s = trimesh.creation.icosphere(subdivisions=1)
    mesh = torchigd.Mesh(s.vertices, s.faces)
    cam = torchigd.Camera.look_at((0, 0, 4), (0, 0, 0), fov=30, width=8, height=8)

    def img(t):
        return torchigd.render(mesh, cam, {"translation": t}, lights=torchigd.PointLight((1, 1, 4), 10.0), spp=1)
    torchigd.jacobian(img, [torch.zeros(3, dtype=F64)])
    img(torch.zeros(3, requires_grad=True)).sum().backward()


def time_to(rows, t_tol, r_tol):
    ok = np.nonzero((rows[:, 1] <= t_tol) & (rows[:, 2] <= r_tol))[0]
    return (float(rows[ok[0], 0]), int(ok[0]) + 1) if len(ok) else (None, None)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lm-iters", type=int, default=30)
    ap.add_argument("--adam-iters", type=int, default=300)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--quick", action="store_true", help="short runs: a smoke test")
    args = ap.parse_args()
    if args.quick:
        args.lm_iters, args.adam_iters, args.size = 4, 8, 64
    cases = [("camera, polytope, 64²", lambda s, n: camera_case(s, n), 0.005, 0.1),
             (f"bunny object, {args.size}²", lambda s, n: object_case(False, s, n, args.size), 0.005, 0.5),
             (f"Spot object, {args.size}²", lambda s, n: object_case(True, s, n, args.size), 0.005, 0.5)]
    warm_up()
    rows, curves = [], {}
    for name, run, t_tol, r_tol in cases:
        adam_iters = args.adam_iters * (5 if name.startswith("camera") else 1)  # Adam crawls there: let it arrive
        res = {s: run(s, n) for s, n in (("lm", args.lm_iters), ("adam", adam_iters))}
        curves[name] = res
        reach = {s: time_to(r, t_tol, r_tol) for s, r in res.items()}
        for s, label in (("lm", "LM"), ("adam", "Adam")):
            r = res[s]
            t, n = reach[s]
            rows.append([name, label, len(r), f"{r[-1, 0]:.1f}", f"{r[-1, 1]:.4f}", f"{r[-1, 2]:.3f}",
                         f"{t:.1f} s ({n} its)" if t is not None else "not reached"])
        tl, ta = reach["lm"][0], reach["adam"][0]
        speedup = (f"{ta / tl:.0f}x" if ta is not None else f"> {res['adam'][-1, 0] / tl:.0f}x") if tl else "-"
        rows[-2].append(speedup)
        rows[-1].append("")
        print(" | ".join(map(str, rows[-2])), "\n" + " | ".join(map(str, rows[-1])), flush=True)
    table = markdown_table(["case", "solver", "iterations", "time (s)", "translation error", "rotation error (deg)",
                            "time to the fixed error", "LM speed-up"], rows)
    print(table)
    with open(os.path.join(HERE, "results_solver.md"), "w") as f:
        f.write("# Pose solver: Levenberg-Marquardt against Adam (16 spp, 2 cores)\n\n" + table +
                "\n\nFixed error: translation <= 0.5% (of the distance for the camera, of the size for objects), "
                "rotation <= 0.1 deg (camera) or 0.5 deg (objects).\n")
    plot(curves)


def plot(curves):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(curves), figsize=(4.2 * len(curves), 6), squeeze=False)
    for j, (name, res) in enumerate(curves.items()):
        for s, style in (("lm", "C0-"), ("adam", "C1-")):
            r = res[s]
            axes[0, j].semilogy(r[:, 0], r[:, 1], style, label="LM" if s == "lm" else "Adam")
            axes[1, j].semilogy(r[:, 0], r[:, 2], style)
        axes[0, j].set_title(name)
        axes[0, j].set_ylabel("translation error")
        axes[1, j].set_ylabel("rotation error (deg)")
        axes[1, j].set_xlabel("wall time (s)")
        axes[0, j].legend()
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "solver_convergence.png"), dpi=90)


if __name__ == "__main__":
    main()
