"""Cost and accuracy of the gradients on the bunny, interior term alone and
with the boundary terms that terms="auto" adds.

1. forward+backward time as a ratio to the forward alone (goal <= 2x);
2. the speed-accuracy trade: for spp 1, 4, 16, 64, 256, the forward+backward
   time and the error of the gradient against a finite-difference reference:
   the scalar loss gradient d(sum w*I)/dt (RMS relative error over seeds) and
   the gradient image dI/dt_y (relative L1, raw and 3x3-smoothed).

On the bunny (self-occlusion and self-shadowing: the interior term alone is
biased there, auto adds the occlusion and shadow terms) and on a convex
ellipsoid lit from the camera (the interior term is the whole derivative and
auto adds nothing). Prints the tables, writes benchmarks/results_gradients.md
and benchmarks/spp_tradeoff_{bunny,ellipsoid}.png.
"""
import argparse
import os

import numpy as np
import torch

import torchigd
from torchigd.finite_differences import box3, image_fd, rel_l1, scalar_fd

from common import HERE, bunny_scene, interleaved_times, markdown_table

F64 = torch.float64


def smooth_weight(size):
    yy, xx = np.mgrid[0:size, 0:size] / size
    return torch.tensor(np.stack([np.sin(3 * xx + 1) * np.cos(2 * yy), np.cos(2 * xx), yy], -1))


def ellipsoid_scene(size):
    """Convex: nothing occludes anything, so the interior term is the whole derivative."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=5)
    mesh = torchigd.Mesh(s.vertices * np.array([0.8, 1.0, 0.6]), s.faces)
    cam = torchigd.Camera.look_at(eye=(0, 0, 4.4), target=(0, 0, 0), fov=30, width=size, height=size)
    return mesh, cam, [torchigd.PointLight((0.0, 0.0, 4.4), 30.0)], 4.4


def named_scene(name, size):
    """("bunny" or "ellipsoid") -> mesh, camera, lights and the camera's distance to the object."""
    if name == "bunny":
        mesh, cam, lights = bunny_scene(size)
        lo, hi = mesh.bounds()
        return mesh, cam, lights, 2.2 * float(np.linalg.norm(hi - lo))
    return ellipsoid_scene(size)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--quick", action="store_true", help="smaller reference, for a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.size, args.ref_spp, args.seeds = 64, 256, 2
    sections = []
    for name in ("bunny", "ellipsoid"):
        sections.append(run_scene(name, args))
    md = "\n\n".join(sections)
    with open(os.path.join(HERE, "results_gradients.md"), "w") as f:
        f.write(md + "\n")
    print(md)


def run_scene(name, args):
    mesh, cam, lights, distance = named_scene(name, args.size)
    h = 0.5 * distance / cam.fx  # half a pixel of image motion
    w = smooth_weight(args.size)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=F64)

    def fwd(spp):
        return lambda: torchigd.render(mesh, cam, {"translation": torch.zeros(3, dtype=F64)}, lights=lights, spp=spp)

    def fwd_bwd(spp, seed=0, terms="interior"):
        def run():
            t = torch.zeros(3, dtype=F64, requires_grad=True)
            (torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=spp, seed=seed, terms=terms)
             * w).sum().backward()
            return float(t.grad[1])
        return run

    t16 = interleaved_times({"fwd": fwd(16), "fwd+bwd": fwd_bwd(16), "auto": fwd_bwd(16, terms="auto")}, repeat=10)
    ratio, ratio_auto = t16["fwd+bwd"] / t16["fwd"], t16["auto"] / t16["fwd"]
    print(f"{name} {args.size}x{args.size}, 16 spp: forward {t16['fwd'] * 1e3:.1f} ms, forward+backward "
          f"{t16['fwd+bwd'] * 1e3:.1f} ms, ratio {ratio:.2f}x (goal <= 2x); with terms='auto' {ratio_auto:.2f}x")

    print(f"finite-difference reference: {args.ref_spp} spp, {args.seeds} seeds, step {h:.3g} (half a pixel)")
    ref_scalar = scalar_fd(mesh, cam, lights, "translation", up, h, w, spp=args.ref_spp, seeds=range(100, 100 + args.seeds))
    ref_value = ref_scalar.mean()
    ref_image = image_fd(mesh, cam, lights, "translation", up, h, spp=args.ref_spp, seeds=range(2))

    rows, curve = [], {"interior": [], "auto": []}
    for spp in (1, 4, 16, 64, 256):
        row = [spp]
        for terms in ("interior", "auto"):
            t = interleaved_times({"fb": fwd_bwd(spp, terms=terms)}, repeat=3 if spp >= 64 else 5)["fb"]
            grads = np.array([fwd_bwd(spp, seed, terms)() for seed in range(args.seeds)])
            scalar_err = float(np.sqrt(np.mean((grads - ref_value) ** 2)) / abs(ref_value))
            gi = torchigd.gradient_image(mesh, cam, {"translation": torch.zeros(3, dtype=F64)}, direction=up,
                                         lights=lights, spp=spp, terms=terms).numpy()
            img_err, img_err_s = rel_l1(gi, ref_image), rel_l1(box3(gi), box3(ref_image))
            row += [f"{t * 1e3:.1f}", f"{scalar_err:.4f}", f"{img_err:.3f}", f"{img_err_s:.3f}"]
            curve[terms].append((spp, t, scalar_err, img_err_s))
            print(f"  spp {spp:4d} {terms:8s}: {t * 1e3:8.1f} ms  loss-gradient error {scalar_err:.4f}  "
                  f"image error {img_err:.3f} (smoothed {img_err_s:.3f})")
        rows.append(row)
    ref_noise = float(ref_scalar.std(ddof=1) / np.sqrt(len(ref_scalar)) / abs(ref_value))
    header = ["spp"] + [f"{c} ({terms})" for terms in ("interior", "auto") for c in
                        ("fwd+bwd ms", "loss-gradient rel. error (RMS)", "gradient image rel. L1", "3x3-smoothed")]
    note = ("The bunny's ears and body occlude each other and shadow each other: with the interior term alone the "
            "loss-gradient error levels off at high spp (the bias of the missing boundary terms); terms='auto' "
            "adds them (edge_spp=4) and the error keeps falling." if name == "bunny" else
            "Convex and lit from the camera: no occlusion or shadow boundary is visible, the interior term is "
            "the whole derivative (auto adds nothing) and the error falls with spp down to the reference's own "
            "noise.")
    md = "\n".join([
        f"## {name} {args.size}x{args.size}, 1 light, Gaussian filter",
        "",
        f"Forward {t16['fwd'] * 1e3:.1f} ms, forward+backward {t16['fwd+bwd'] * 1e3:.1f} ms at 16 spp: "
        f"**{ratio:.2f}x** the forward (goal <= 2x); with terms='auto' {t16['auto'] * 1e3:.1f} ms, "
        f"{ratio_auto:.2f}x.",
        "",
        f"Reference: central finite differences, {args.ref_spp} spp, step half a pixel; its own relative "
        f"standard error {ref_noise:.4f}. The loss is sum(w * I) with a smooth weight image w; motion: +y.",
        "",
        markdown_table(header, rows),
        "",
        note,
    ])
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
        for terms, style in (("interior", "--"), ("auto", "-")):
            c = np.array(curve[terms])
            ax[0].loglog(c[:, 0], c[:, 1] * 1e3, "o" + style, label=f"terms={terms}")
            ax[1].loglog(c[:, 1] * 1e3, c[:, 2], "o" + style, label=f"loss gradient (RMS rel.), {terms}")
            ax[1].loglog(c[:, 1] * 1e3, c[:, 3], "s" + style, label=f"gradient image (rel. L1, 3x3), {terms}")
            for spp, t, e, _ in curve[terms]:
                ax[1].annotate(str(int(spp)), (t * 1e3, e), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax[0].legend(fontsize=8)
        ax[1].set(xlabel="forward+backward (ms)", ylabel="error vs finite differences", title="speed vs accuracy")
        ax[1].legend(fontsize=6)
        fig.suptitle(name)
        fig.tight_layout()
        fig.savefig(os.path.join(HERE, f"spp_tradeoff_{name}.png"), dpi=110)
        plt.close(fig)
    except ImportError:
        print("matplotlib not installed: no plot")
    return md


if __name__ == "__main__":
    main()
