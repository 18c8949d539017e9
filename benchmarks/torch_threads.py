"""What torch's own OpenMP threads cost a render loop, and the two ways to stop it.

torchigd renders on its own threads; torch runs a parallel op (a loss on an
image of more than ~32k values: 105² rgb and up) on its OpenMP team, whose
workers then spin, by default, for a while before they sleep, on the cores
the next render's threads need. Two settings stop that:

1. torch.set_num_threads(1): torch's ops run on the calling thread alone.
   Measured in this process: forward+backward of mean(img^2) (interior term,
   16 spp) with torch's default thread count and with 1, alternating, as the
   median of the per-round ratio (1 thread / default) and its quartiles.
2. OMP_WAIT_POLICY=PASSIVE (read once, when torch is imported): the workers
   sleep at once, and torch keeps them for its own large ops. An environment
   variable cannot change within a process, so this part alternates child
   processes with it, without it and with OMP_NUM_THREADS=1 (torch's one
   thread from the start), each running the pose-fit demo
   (examples/pose_fit.py, 128², Adam and Levenberg-Marquardt) and reporting
   the fit's own wall time (the loop, without start-up).

Writes benchmarks/results_torch_threads.md.
"""
import argparse
import os
import re
import subprocess
import sys

import numpy as np
import torch

from common import HERE, interleaved_runs, markdown_table, write_results
from speed import forward_backward, scenes

EXAMPLE = os.path.join(HERE, "..", "examples", "pose_fit.py")


def in_process_table(sizes, repeat):
    default = torch.get_num_threads()
    rows = []
    for size in sizes:
        for name, made in scenes(size):
            step = forward_backward(*made[:3], "interior")

            def with_threads(n):
                def run():
                    torch.set_num_threads(n)
                    step()
                return run

            try:
                t = interleaved_runs({"default": with_threads(default), "one": with_threads(1)},
                                     repeat if size <= 256 else max(3, repeat // 4), 1)
            finally:
                torch.set_num_threads(default)
            ratio = t["one"] / t["default"]
            q1, med, q3 = np.percentile(ratio, [25, 50, 75])
            rows.append([f"{size}²", name, f"{t['default'].min() * 1e3:.1f}", f"{t['one'].min() * 1e3:.1f}",
                         f"{med:.3f} [{q1:.3f}, {q3:.3f}]"])
            print(" | ".join(rows[-1]), flush=True)
    return markdown_table(["size", "mesh", f"default ({default} threads) ms", "1 thread ms",
                           "1 thread / default (median [quartiles])"], rows)


SETTINGS = {"default": {}, "OMP_WAIT_POLICY=PASSIVE": {"OMP_WAIT_POLICY": "PASSIVE"},
            "OMP_NUM_THREADS=1": {"OMP_NUM_THREADS": "1"}}  # the last: torch.set_num_threads(1) from the start


def fit_seconds(solver, setting):
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    env.update(SETTINGS[setting])
    out = subprocess.run([sys.executable, EXAMPLE, "--quiet", "--solver", solver, "--out",
                          os.path.join(HERE, "..", "out", "torch_threads")], env=env, capture_output=True,
                         text=True, check=True).stdout
    return float(re.search(r"iterations in ([0-9.]+) s", out).group(1))


def process_table(rounds):
    rows = []
    for solver in ("adam", "lm"):
        t = {k: [] for k in SETTINGS}
        for _ in range(rounds):
            for k in SETTINGS:
                t[k].append(fit_seconds(solver, k))
        row = [f"pose_fit.py --solver {solver}", f"{min(t['default']):.2f}"]
        for k in list(SETTINGS)[1:]:
            ratio = np.array(t[k]) / np.array(t["default"])
            row.append(f"{min(t[k]):.2f} ({np.median(ratio):.3f}, {ratio.min():.3f}–{ratio.max():.3f})")
        rows.append(row)
        print(" | ".join(rows[-1]), flush=True)
    return markdown_table(["demo (128², 16 spp): the fit's loop", "default s"] +
                          [f"{k} s (/ default: median, range)" for k in list(SETTINGS)[1:]], rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256, 1024])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3, help="child-process pairs per demo")
    ap.add_argument("--quick", action="store_true", help="128² only, few repeats, one round: a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.repeat, args.rounds = [128], 4, 1
    parts = [("torch.set_num_threads(1) against torch's default, forward+backward in one process (interior, 16 spp)",
              in_process_table(args.sizes, args.repeat)),
             ("OMP_WAIT_POLICY=PASSIVE and OMP_NUM_THREADS=1 against the default, the pose-fit demo in alternating processes",
              process_table(args.rounds))]
    write_results("results_torch_threads.md", "torch's OpenMP threads beside the renderer's (2 cores)", parts)


if __name__ == "__main__":
    main()
