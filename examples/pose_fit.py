"""Pose fitting with torchigd: recover a hidden pose from a rendered target.

A target image is rendered at a hidden pose; the fit starts from a perturbed
pose and recovers it through torchigd.render, with torch.optim.Adam or
torchigd.optim.LevenbergMarquardt (``--solver lm``).

Scenes and losses:

- default: the bundled Stanford bunny, rgb loss, translation off by 20% of
  its size and rotation by 20 degrees;
- ``--spot``: Keenan Crane's textured Spot, smooth-shaded, under ambient +
  directional + point light, off by 30 degrees and 20% of its size;
- ``--mask``: a silhouette-only fit (the mask output) of the bunny from 30 degrees;
- ``--depth``: rgb + depth (an RGB-D tracker's loss);
- ``--camera``: recover the camera's pose instead (10% of the size and 3
  degrees about the camera centre, so that the bunny stays in view);
- ``--wall``: a lit wall behind the bunny, which receives its shadow: the
  default ``terms="auto"`` adds the occlusion and shadow boundary terms
  (``--terms interior`` shows the difference).

Writes out/pose_fit.png (target | start | current | final, and |final - target|)
and out/pose_fit_curves.png (loss and pose errors per iteration), and prints
``final: translation_error=... rotation_error_deg=...`` (translation error as a
fraction of the object's size).
"""
import argparse
import math
import os
import time

import numpy as np
import torch
from tqdm import tqdm

import torchigd
from render_bunny import bunny_scene

HERE = os.path.dirname(os.path.abspath(__file__))
F64 = torch.float64


def rotation_angle_deg(Ra, Rb):
    """Angle of the rotation Ra Rb^T, degrees."""
    c = (torch.trace(Ra @ Rb.T) - 1) / 2
    return math.degrees(math.acos(float(c.clamp(-1, 1))))


def perturbation(size, rng, translation_frac, rotation_deg):
    """A translation of `translation_frac` of `size` and a rotation of `rotation_deg`, in random directions."""
    d = rng.normal(size=3)
    axis = rng.normal(size=3)
    return (torch.tensor(translation_frac * size * d / np.linalg.norm(d), dtype=F64),
            torch.tensor(math.radians(rotation_deg) * axis / np.linalg.norm(axis), dtype=F64))


def wall_behind(mesh):
    """A wall facing the camera of bunny_scene, 0.6 sizes behind the bunny's centre."""
    lo, hi = mesh.bounds()
    c, d = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    z = c[2] - 0.6 * d
    v = np.array([[c[0] - 2 * d, c[1] - 2 * d, z], [c[0] + 2 * d, c[1] - 2 * d, z],
                  [c[0] + 2 * d, c[1] + 2 * d, z], [c[0] - 2 * d, c[1] + 2 * d, z]])
    return torchigd.Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), albedo=(0.55, 0.6, 0.65))


def spot_scene(size=128):
    """Spot (Keenan Crane, public domain), textured and smooth-shaded, seen from the front-left."""
    mesh = torchigd.Mesh.load(os.path.join(HERE, "data", "spot", "spot_triangulated.obj"),
                              texture=os.path.join(HERE, "data", "spot", "spot_texture.png"), smooth=True)
    lo, hi = mesh.bounds()
    c, d = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cam = torchigd.Camera.look_at(eye=c + d * np.array([0.9, 0.45, -1.4]), target=c, fov=32, width=size, height=size)
    lights = [torchigd.AmbientLight(0.25), torchigd.DirectionalLight((0.5, -1.0, -0.6), 2.0),
              torchigd.PointLight(c + d * np.array([-1.0, 1.5, 1.5]), 2.5 * d * d)]
    return mesh, cam, lights


def fit(args):
    if args.spot:
        mesh, cam, lights = spot_scene(args.size)
    else:
        mesh, cam, lights = bunny_scene(args.size)
    lo, hi = mesh.bounds()
    size = float(np.linalg.norm(hi - lo))
    meshes = [mesh, wall_behind(mesh)] if args.wall else [mesh]
    rng = np.random.default_rng(args.seed)
    t_key, r_key = ("camera_translation", "camera_rotation") if args.camera else ("translation", "rotation")
    true_t = torch.zeros(3, dtype=F64)
    true_r = torch.tensor([0.0, 0.3, 0.0], dtype=F64) if not args.camera else torch.zeros(3, dtype=F64)
    dt, dr = perturbation(size, rng, 0.1 if args.camera else 0.2, args.degrees)
    outputs = ("mask",) if args.mask else (("rgb", "depth") if args.depth else ("rgb",))

    def pose(t, r):
        """params for the object's (or the camera's) pose; the wall stays put (its rows cost no backward work)."""
        if args.camera or not args.wall:
            return {t_key: t, r_key: r}
        return {t_key: [t, None], r_key: [r, None]}

    def images(t, r, spp, seed):
        out = torchigd.render(meshes, cam, pose(t * size, r), lights=lights, spp=spp, seed=seed, terms=args.terms,
                              outputs=outputs)
        return out

    def residual(out, target):
        parts = [(out[k].double() - target[k]) * (1.0 / size if k == "depth" else 1.0) for k in outputs]
        return torch.cat([p.reshape(p.shape[:2] + (-1,)) for p in parts], -1)  # (H, W, C) for the pyramid

    with torch.no_grad():
        target = {k: v.double() for k, v in images(true_t / size, true_r, args.target_spp, 12345).items()}
    # optimise in units of the object's size (translation) and radians (rotation)
    t_hat = ((true_t + dt) / size).clone()
    r_var = torchigd.matrix_to_axis_angle(torchigd.axis_angle_to_matrix(dr) @ torchigd.axis_angle_to_matrix(true_r))
    with torch.no_grad():
        start = images(t_hat, r_var, args.target_spp, 1)
    history, snapshots = [], {}
    t0 = time.perf_counter()
    if args.solver == "lm":
        opt = torchigd.optim.LevenbergMarquardt([t_hat, r_var], pyramid=4)
    else:
        t_hat.requires_grad_(True)
        r_var.requires_grad_(True)
        opt = torch.optim.Adam([t_hat, r_var], lr=args.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=args.iters, eta_min=args.lr * 0.05)
    bar = tqdm(range(args.iters), desc=f"pose fit ({args.solver})", unit="it", disable=args.quiet)
    for it in bar:
        if args.solver == "lm":
            loss = opt.step(lambda t, r: residual(images(t, r, args.spp, it), target)) / residual(start, target).numel()
        else:
            opt.zero_grad()
            res = residual(images(t_hat, r_var, args.spp, it), target)
            loss = 0.5 * res.square().mean()
            loss.backward()
            opt.step()
            sched.step()
        with torch.no_grad():
            t_err = float((t_hat * size - true_t).norm()) / size
            r_err = rotation_angle_deg(torchigd.axis_angle_to_matrix(r_var), torchigd.axis_angle_to_matrix(true_r))
        history.append((float(loss.detach()), t_err, r_err, time.perf_counter() - t0))
        bar.set_postfix(loss=f"{float(loss.detach()):.2e}", t_err=f"{t_err:.4f}", r_err=f"{r_err:.2f}deg")
        if it == args.iters // 4:
            with torch.no_grad():
                snapshots["current"] = images(t_hat, r_var, args.target_spp, 3)
    elapsed = time.perf_counter() - t0
    with torch.no_grad():
        final = images(t_hat, r_var, args.target_spp, 2)
    mode = ("camera" if args.camera else "object") + (" (wall)" if args.wall else "") + \
        (", silhouette" if args.mask else "") + (", rgb + depth" if args.depth else "")
    shown = outputs[0]
    return dict(target=target[shown], start=start[shown], current=snapshots.get("current", final)[shown],
                final=final[shown], snapshot_iter=args.iters // 4, history=np.array(history), elapsed=elapsed,
                mode=("Spot " if args.spot else "bunny ") + mode)


def save_figures(res, out):
    from PIL import Image, ImageDraw

    os.makedirs(out, exist_ok=True)
    exposure = 1.0 / max(float(res["target"].max()), 1e-12)
    tiles = [torchigd.io.to_srgb8(res[k], exposure) for k in ("target", "start", "current", "final")]
    diff = (res["final"].double() - res["target"].double()).abs()
    tiles.append(torchigd.io.to_srgb8(diff, 4 * exposure))
    gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    strip = np.concatenate(sum(([t, gap] for t in tiles), [])[:-1], axis=1)
    labelled = np.full((strip.shape[0] + 14, strip.shape[1], 3), 255, np.uint8)
    labelled[14:] = strip
    img = Image.fromarray(labelled)
    draw = ImageDraw.Draw(img)
    step = tiles[0].shape[1] + 4
    for i, name in enumerate(("target", "start", "iteration %d" % res["snapshot_iter"], "final", "|final-target| x4")):
        draw.text((i * step + 2, 1), name, fill=(0, 0, 0))
    img.save(os.path.join(out, "pose_fit.png"))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        h = res["history"]
        fig, ax = plt.subplots(1, 3, figsize=(11, 3))
        ax[0].semilogy(h[:, 0]); ax[0].set(title="loss", xlabel="iteration")
        ax[1].semilogy(h[:, 1]); ax[1].axhline(0.005, ls="--", c="gray")
        ax[1].set(title="translation error / size", xlabel="iteration")
        ax[2].semilogy(h[:, 2]); ax[2].axhline(0.5, ls="--", c="gray")
        ax[2].set(title="rotation error (deg)", xlabel="iteration")
        fig.suptitle(res["mode"])
        fig.tight_layout()
        fig.savefig(os.path.join(out, "pose_fit_curves.png"), dpi=100)
        plt.close(fig)
    except ImportError:
        pass


def parse_args(argv=None):
    """The demo's options (defaults filled in per mode)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spot", action="store_true", help="the textured, smooth-shaded Spot under three lights")
    ap.add_argument("--mask", action="store_true", help="fit the silhouette (mask output) only")
    ap.add_argument("--depth", action="store_true", help="fit rgb and depth")
    ap.add_argument("--camera", action="store_true", help="recover a perturbed camera pose instead of the object's")
    ap.add_argument("--wall", action="store_true", help="a lit wall behind the bunny (boundary terms needed)")
    ap.add_argument("--solver", choices=["adam", "lm"], default="adam",
                    help="torch.optim.Adam, or torchigd.optim.LevenbergMarquardt (tens of steps)")
    ap.add_argument("--terms", default="auto", choices=["auto", "interior", "all"], help="gradient terms (render's terms)")
    ap.add_argument("--size", type=int, default=128, help="image width and height")
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel per iteration")
    ap.add_argument("--target-spp", type=int, default=128)
    ap.add_argument("--iters", type=int, default=None,
                    help="default 200 for Adam (400 with --camera: a sideways camera shift and a small turn look "
                         "alike for a distant object, and Adam walks along that valley), 30 for LM")
    ap.add_argument("--lr", type=float, default=None, help="Adam's learning rate (default 0.02; 0.05 with --camera)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the perturbation")
    ap.add_argument("--degrees", type=float, default=None,
                    help="rotation of the start pose (default 20; 30 with --spot or --mask; 3 with --camera)")
    ap.add_argument("--out", default="out")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.mask and args.depth:
        ap.error("--mask and --depth are different losses: pick one")
    if args.iters is None:
        args.iters = 30 if args.solver == "lm" else (400 if args.camera else 200)
    if args.lr is None:
        args.lr = 0.05 if args.camera else 0.02
    if args.degrees is None:
        args.degrees = 3.0 if args.camera else (30.0 if (args.spot or args.mask) else 20.0)
    return args


def main(argv=None):
    args = parse_args(argv)
    res = fit(args)
    save_figures(res, args.out)
    t_err, r_err = res["history"][-1, 1], res["history"][-1, 2]
    print(f"{res['mode']} pose, {args.size}x{args.size}, {args.spp} spp, {args.solver}, {args.iters} iterations in "
          f"{res['elapsed']:.1f} s -> {args.out}/pose_fit.png, {args.out}/pose_fit_curves.png")
    print(f"final: translation_error={t_err:.4f} rotation_error_deg={r_err:.3f}")
    return res


if __name__ == "__main__":
    main()
