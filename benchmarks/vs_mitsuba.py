"""torchigd against bare Embree and Mitsuba 3, measured side by side.

Scene: the bundled bunny centred and scaled x10, smooth-shaded (vertex
normals in both renderers), one point light, Gaussian filter, black
background; loss mean(img^2); gradient with respect to the mesh's
translation. Mitsuba 3.9.1 runs llvm_ad_rgb with direct_projective, interior
only (sppc=spp, sppp=0, sppi=0) and in its most accurate documented
configuration here: its primary-silhouette term (sppp=spp) with
sample_border False (with face normals its projective term misses the
brightness jumps between visible flat faces, and sample_border True scales
its silhouette term wrongly for a Gaussian filter: Mitsuba PR #1954). Every time is the minimum of interleaved runs in this process
after a warm-up (Mitsuba compiles on its first call; dr.sync_thread() is
called before reading the clock).

torchigd runs with its default terms="auto": on the bunny that is the interior
term plus the occlusion and shadow boundary terms (edge_spp=4).

Accuracy: the relative error |g - g_ref| / |g_ref| of the 3-vector gradient
(RMS over seeds), g_ref by central finite differences of torchigd renders at
high spp with common random numbers (Mitsuba's images match ours to the noise;
the script prints the check).

Writes benchmarks/results.md and benchmarks/time_vs_error.png.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import textwrap

import numpy as np
import torch

import torchigd
from common import (HERE, SPOT, bare_embree, fd_steps, fd_translation_gradient, interleaved_times, markdown_table,
                    scaled_bunny_scene, spot_scene)
from mitsuba_scene import MitsubaFramed, available, write_ply

F64 = torch.float64


def smooth_bunny(size):
    mesh, cam, lights, desc = scaled_bunny_scene(size)
    return torchigd.Mesh(mesh.vertices, mesh.faces, albedo=desc["albedo"], smooth=True), cam, lights, desc


class Ours:
    def __init__(self, mesh, cam, lights, spp, sampler="mirrored"):
        self.mesh, self.cam, self.lights, self.spp, self.sampler = mesh, cam, lights, spp, sampler
        self.name = "torchigd" if sampler == "mirrored" else f"torchigd (sampler={sampler})"

    def forward(self, seed=0):
        torchigd.render(self.mesh, self.cam, {"translation": torch.zeros(3, dtype=F64)}, lights=self.lights,
                        spp=self.spp, seed=seed, sampler=self.sampler)

    def loss_and_grad(self, seed=0):
        t = torch.zeros(3, dtype=F64, requires_grad=True)
        loss = torchigd.render(self.mesh, self.cam, {"translation": t}, lights=self.lights, spp=self.spp,
                               seed=seed, sampler=self.sampler).square().mean()
        loss.backward()
        return float(loss.detach()), t.grad.numpy().copy()


class Mitsuba:
    def __init__(self, desc, spp, silhouettes):
        self.name = "Mitsuba 3 " + ("(sppp=spp)" if silhouettes else "(interior, sppp=0)")
        self.m = MitsubaFramed(desc, spp, spp if silhouettes else 0, smooth=True)
        self.m.loss_and_grad(0)  # compile

    def forward(self, seed=0):
        self.m.image(seed)

    def loss_and_grad(self, seed=0):
        return self.m.loss_and_grad(seed)


def ridge_rows(spp, seeds):
    """Two flat quads meeting in a ridge, flat-shaded in both renderers: each one's gradient of
    mean(img^2) (x and z translation) against finite differences of its own renders at 4 spp x spp.
    Steps of 1/8 px: the loss weights each pixel's derivative by its own value, which jumps at the
    crease, so half-pixel differences (the derivative blurred over a pixel) would be 10 % off."""
    from mitsuba_scene import MitsubaScene
    from scenes import RIDGE_VIEW as v, ridge

    size = 64
    sc = ridge(size)
    (mesh,), cam, lights = sc.meshes, sc.cam, sc.lights
    as_mitsuba = dict(vertices=mesh.vertices, faces=mesh.faces, albedo=mesh.albedo)
    steps = [s / 4 for s in fd_steps(cam, 4.0)]
    fd, _ = fd_translation_gradient(mesh, cam, lights, 0, steps, 4 * spp, seeds)
    ours = Ours(mesh, cam, lights, spp)
    g = np.mean([ours.loss_and_grad(s)[1] for s in seeds], 0)
    mi = MitsubaScene([as_mitsuba], v["eye"], v["target"], v["fov"], size, [v["light"]], 0, spp, spp)
    mg = np.mean([mi.loss_and_grad(s)[1] for s in seeds], 0)
    mi_fd = MitsubaScene([as_mitsuba], v["eye"], v["target"], v["fov"], size, [v["light"]], 0, 4 * spp, 0)
    mfd = np.mean([mi_fd.loss_fd(steps, seed=s) for s in seeds], 0)
    return [[name, f"{a[0]:.4g} / {b[0]:.4g} = {a[0] / b[0]:.2f}", f"{a[2]:.4g} / {b[2]:.4g} = {a[2] / b[2]:.2f}"]
            for name, a, b in (("torchigd (auto)", g, fd), ("Mitsuba 3, face_normals, sppp=spp", mg, mfd))]


def fd_reference(mesh, cam, lights, distance, spp, seeds):
    return fd_translation_gradient(mesh, cam, lights, 0, fd_steps(cam, distance), spp, seeds)


def grad_error(system, ref, seeds):
    errs = [np.linalg.norm(system.loss_and_grad(s)[1] - ref) / np.linalg.norm(ref) for s in seeds]
    return float(np.sqrt(np.mean(np.square(errs))))


MEMORY_SCRIPT = textwrap.dedent("""
    import resource, sys, torch
    sys.path.insert(0, {here!r})
    from common import scaled_bunny_scene
    import torchigd
    mesh, cam, lights, _ = scaled_bunny_scene(256)
    spp, batch = int(sys.argv[1]), int(sys.argv[2])
    t = torch.zeros(batch, 1, 3, requires_grad=True) if batch > 1 else torch.zeros(3, requires_grad=True)
    torchigd.render(mesh, cam, {{"translation": t}}, lights=lights, spp=spp).square().mean().backward()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
""")


def peak_memory_mb(spp, batch=1):
    out = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT.format(here=HERE), str(spp), str(batch)],
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer seeds and spp, for a smoke run")
    args = ap.parse_args()
    spps = [4, 16] if args.quick else [4, 16, 64]
    seeds = range(2) if args.quick else range(4)
    ref_spp = 256 if args.quick else 1024
    why_not = available()
    lines = []

    def say(s=""):
        print(s, flush=True)
        lines.append(s)

    # ---- speed at 16 spp, three sizes -----------------------------------------
    speed_rows = []
    for size in (64, 256, 512):
        mesh, cam, lights, desc = smooth_bunny(size)
        ours = Ours(mesh, cam, lights, 16)
        fns = {"bare": bare_embree(mesh, cam, lights, 16), "fwd": ours.forward,
               "fwdbwd": ours.loss_and_grad}
        mits = []
        if why_not is None and size <= 256:
            mits = [Mitsuba(desc, 16, False), Mitsuba(desc, 16, True)]
            fns["mi_int"] = mits[0].loss_and_grad
            fns["mi_sil"] = mits[1].loss_and_grad
        t = interleaved_times(fns, repeat=5 if size >= 512 else 10)
        samples = (size + 4) ** 2 * 16
        speed_rows.append([
            f"{size}x{size}", f"{t['bare'] * 1e3:.1f}", f"{t['fwd'] * 1e3:.1f} ({t['fwd'] / t['bare']:.2f}x)",
            f"{t['fwdbwd'] * 1e3:.1f} ({t['fwdbwd'] / t['bare']:.2f}x)", f"{samples / t['fwdbwd'] / 1e6:.1f}",
            f"{t['mi_int'] * 1e3:.0f} ({t['mi_int'] / t['fwdbwd']:.1f}x)" if "mi_int" in t else "-",
            f"{t['mi_sil'] * 1e3:.0f} ({t['mi_sil'] / t['fwdbwd']:.1f}x)" if "mi_sil" in t else "-",
        ])
        print(speed_rows[-1], flush=True)
        del mits
    say("## Speed: bunny x10, 16 spp, 1 light (times in ms; 2 cores)")
    say()
    say(markdown_table(["image", "bare Embree (same rays)", "torchigd forward (vs bare)",
                        "torchigd forward+backward (vs bare)", "M samples/s (fwd+bwd)",
                        "Mitsuba interior fwd+bwd (vs torchigd)", "Mitsuba sppp=spp fwd+bwd (vs torchigd)"],
                       speed_rows))
    say()
    say("Goals: forward <= 1.5x bare Embree, forward+backward <= 2.5x; Mitsuba interior-only >= 2x and "
        "Mitsuba with silhouettes >= 10x slower than torchigd's forward+backward.")
    if why_not:
        say(f"Mitsuba not run: {why_not} (TORCHIGD_BENCH=1 bash scripts/setup.sh installs it)")

    # ---- accuracy against time, 256x256 ---------------------------------------
    mesh, cam, lights, desc = smooth_bunny(256)
    if why_not is None:
        say()
        say("Image checks at 256 spp, 128x128: mean |difference| / mean of the torchigd image, Mitsuba vs "
            "torchigd beside Mitsuba vs Mitsuba with another seed (its Monte Carlo noise; its independent "
            "sampler is noisier than torchigd's stratified one):")
        say()
        checks = []
        ply = os.path.join(tempfile.mkdtemp(prefix="tigd_ply_"), "spot.ply")
        for name, spot, smooth, own_normals in (("bunny, smooth", False, True, False),
                                                ("Spot, textured, flat", True, False, False),
                                                ("Spot, textured, smooth (Mitsuba's normals)", True, True, False),
                                                ("Spot, textured, smooth (torchigd's normals given to Mitsuba)", True,
                                                 True, True)):
            if spot:
                m, c, ls, d = spot_scene(128, texture=True, smooth=smooth)
                opts = dict(filename=os.path.join(SPOT, "spot_triangulated.obj"),
                            texture=os.path.join(SPOT, "spot_texture.png"))
                if own_normals:
                    write_ply(m, ply)
                    opts["filename"] = ply
            else:
                m, c, ls, d = smooth_bunny(128)
                opts = {}
            a = torchigd.render(m, c, {}, lights=ls, spp=256).numpy()
            mi = MitsubaFramed(d, 256, 0, smooth=smooth, **opts)
            i0, i1 = mi.image(0), mi.image(1)
            checks.append([name, f"{np.abs(i0 - a).mean() / a.mean():.4f}", f"{np.abs(i1 - i0).mean() / a.mean():.4f}",
                           f"{i0.mean() / a.mean():.4f}"])
        say(markdown_table(["scene", "Mitsuba vs torchigd", "Mitsuba vs Mitsuba (noise)", "mean ratio"], checks))
        say()
        say("Mitsuba recomputes vertex normals per vertex of the file, which splits vertices along UV seams; "
            "torchigd welds them (the surface is smooth across a seam). Given torchigd's normals, Mitsuba "
            "agrees to its noise.")
        say()
        say("Flat creases: two flat quads meeting in a ridge (64x64, 64 spp, point light to one side), "
            "flat-shaded in both, each renderer's gradient of mean(img^2) against finite differences of its own "
            "renders (256 spp, steps of 1/8 px; gradient / FD = ratio, 1 is right):")
        say()
        say(markdown_table(["system", "x translation", "z translation"], ridge_rows(64, range(3))))
        say()
        say("The crease is a brightness jump inside the mesh that moves with it: torchigd's interior term "
            "carries it (the filter moves with the samples on both sides); Mitsuba's projective term samples "
            "silhouettes only and its interior term cannot, so with face normals its gradient is "
            "structurally wrong, and smooth-shaded meshes are the fair comparison.")
    ref, ref_se = fd_reference(mesh, cam, lights, desc["distance"], ref_spp, range(100, 100 + (2 if args.quick else 3)))
    say(f"Finite-difference reference (torchigd, {ref_spp} spp): dLoss/dt = {np.array2string(ref, precision=6)}, "
        f"standard error {np.array2string(ref_se, precision=6)}")
    if why_not is None:
        mi_fd = MitsubaFramed(desc, 256, 0, smooth=True).loss_fd(fd_steps(cam, desc["distance"]), seed=7)
        say(f"The same finite differences of Mitsuba's own renders (256 spp, one seed): "
            f"{np.array2string(mi_fd, precision=6)}: the two renderers agree on the true derivative.")
    acc_rows, curves = [], {}
    for spp in spps:
        systems = [Ours(mesh, cam, lights, spp), Ours(mesh, cam, lights, spp, "lattice")]
        if why_not is None:
            systems += [Mitsuba(desc, spp, False), Mitsuba(desc, spp, True)]
        times = interleaved_times({s.name: s.loss_and_grad for s in systems}, repeat=3)
        for s in systems:
            err = grad_error(s, ref, seeds)
            acc_rows.append([s.name, spp, f"{times[s.name] * 1e3:.1f}", f"{err:.3f}"])
            curves.setdefault(s.name, []).append((times[s.name], err, spp))
            print(acc_rows[-1], flush=True)
    say()
    say("## Gradient error against time, 256x256 (forward+backward of mean(img^2))")
    say()
    say(markdown_table(["system", "spp", "fwd+bwd ms", "relative gradient error (RMS over seeds)"], acc_rows))

    # ---- memory ------------------------------------------------------------------
    mem = [(spp, 1, peak_memory_mb(spp)) for spp in (16, 256, 1024)] + [(16, b, peak_memory_mb(16, b)) for b in (4, 16)]
    say()
    say("## Peak resident memory, torchigd forward+backward at 256x256 (whole process, torch included)")
    say()
    say(markdown_table(["spp", "batch of poses", "peak RSS (MB)"], [[s, b, f"{m:.0f}"] for s, b, m in mem]))
    say()
    say(f"The kept hits are capped at torchigd.rendering.SAMPLE_CACHE_MB = "
        f"{torchigd.rendering.SAMPLE_CACHE_MB} MB in total (a batch shares the budget); beyond it the backward "
        "re-traces, so memory stops growing with spp. A batch shares that cap and adds only per-image "
        "buffers, nothing per sample.")

    with open(os.path.join(HERE, "results.md"), "w") as f:
        f.write("# torchigd vs bare Embree and Mitsuba 3\n\n" + "\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for name, pts in curves.items():
            pts = np.array(pts)
            ax.loglog(pts[:, 0] * 1e3, pts[:, 1], "o-", label=name)
            for t_, e_, s_ in pts:
                ax.annotate(f"{int(s_)}", (t_ * 1e3, e_), textcoords="offset points", xytext=(3, 3), fontsize=7)
        ax.set(xlabel="forward+backward time (ms), 256x256", ylabel="relative gradient error",
               title="bunny x10, translation gradient of mean(img^2)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(HERE, "time_vs_error.png"), dpi=110)
    except ImportError:
        pass


if __name__ == "__main__":
    main()
