"""Fitting one pose from many views across processes with torch.distributed.

Each rank renders its share of the views (views rank, rank + world, ...);
the ranks then agree on every update:

- Adam: the loss's gradient is all-reduced (summed) before each step, as
  DistributedDataParallel would do for a model's parameters;
- Levenberg-Marquardt (``torchigd.optim.LevenbergMarquardt``, which does it
  itself when a process group is initialised): the normal equations J^T J and
  J^T r (a few numbers per parameter) and the objectives are all-reduced.

Run on one machine with 2 processes::

    python examples/distributed_fit.py --nproc 2            # spawns them (gloo, CPU)
    torchrun --nproc_per_node=2 examples/distributed_fit.py  # or let torchrun do it

On several machines, run ``torchrun --nnodes=N --nproc_per_node=P
--rdzv_backend=c10d --rdzv_endpoint=HOST:PORT examples/distributed_fit.py`` on
each of them: the script reads its rank and world size from the environment
that torchrun sets. The result equals the single-process fit within float
rounding (the partial sums are added in another order), not bit for bit.
"""
import argparse
import math
import os
import sys

import numpy as np
import torch
import torch.distributed as dist

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import torchigd  # noqa: E402
from render_bunny import bunny_scene  # noqa: E402

F64 = torch.float64


def views(size, count=4):
    """Cameras around the bunny, and its light."""
    mesh, cam, lights = bunny_scene(size)
    lo, hi = mesh.bounds()
    c, d = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cams = [torchigd.Camera.look_at(c + 2.2 * d * np.array([math.sin(a), 0.25, math.cos(a)]), c, fov=30,
                                    width=size, height=size) for a in np.linspace(-0.8, 0.8, count)]
    return mesh, cams, lights, d


def fit(rank, world, method="lm", size=48, iters=8, spp=8):
    """Recovers the bunny's pose from all the views; this rank renders views[rank::world]."""
    mesh, cams, lights, d = views(size)
    mine = cams[rank::world]
    true_t, true_r = torch.zeros(3, dtype=F64), torch.tensor([0.0, 0.3, 0.0], dtype=F64)
    with torch.no_grad():
        target = torchigd.render(mesh, mine, {"translation": true_t, "rotation": true_r}, lights=lights, spp=64,
                                 seed=999).double()
    t = torch.tensor([0.06, -0.03, 0.04], dtype=F64) * d
    r = torchigd.matrix_to_axis_angle(torchigd.axis_angle_to_matrix(torch.tensor([0.15, -0.2, 0.1], dtype=F64))
                                      @ torchigd.axis_angle_to_matrix(true_r))
    step = {"k": 0}

    def residual(t, r):
        return torchigd.render(mesh, mine, {"translation": t, "rotation": r}, lights=lights, spp=spp,
                               seed=step["k"]) - target

    if method == "lm":
        opt = torchigd.optim.LevenbergMarquardt([t, r])
        for k in range(iters):
            step["k"] = k
            opt.step(residual)
    else:
        t.requires_grad_(True)
        r.requires_grad_(True)
        opt = torch.optim.Adam([t, r], lr=0.01)
        for k in range(iters):
            step["k"] = k
            opt.zero_grad()
            (0.5 * residual(t, r).square().sum()).backward()
            if world > 1:
                for p in (t, r):
                    dist.all_reduce(p.grad)
            opt.step()
    return t.detach(), r.detach()


def _worker(rank, world, init, method, out):
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        t, r = fit(rank, world, method)
        if rank == 0:
            torch.save({"t": t, "r": r}, out)
        # both ranks done with the group before either tears it down: gloo aborts now and then
        # ("terminate called without an active exception") when one side destroys it first
        dist.barrier()
    finally:
        dist.destroy_process_group()


def run_spawned(world, method, out, init):
    """world processes on this machine (gloo), rank 0 saving the result to ``out``."""
    torch.multiprocessing.spawn(_worker, args=(world, init, method, out), nprocs=world, join=True)
    return torch.load(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nproc", type=int, default=None, help="spawn this many processes (else: run under torchrun)")
    ap.add_argument("--method", choices=["lm", "adam"], default="lm")
    ap.add_argument("--out", default="out/distributed_fit.pt")
    args = ap.parse_args()
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    if args.nproc:
        import tempfile

        init = "file://" + os.path.join(tempfile.mkdtemp(), "rendezvous")
        res = run_spawned(args.nproc, args.method, args.out, init)
    else:  # torchrun sets RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT
        dist.init_process_group("gloo")
        t, r = fit(dist.get_rank(), dist.get_world_size(), args.method)
        res = {"t": t, "r": r}
        dist.barrier()
        dist.destroy_process_group()
    single = fit(0, 1, args.method)
    print(f"{args.method}: distributed t={res['t'].numpy()}, single-process t={single[0].numpy()}, "
          f"max difference {max(float((res['t'] - single[0]).abs().max()), float((res['r'] - single[1]).abs().max())):.2e}")


if __name__ == "__main__":
    main()
