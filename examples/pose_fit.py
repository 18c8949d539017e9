"""Pose fitting on the bundled Stanford bunny with torchigd.

A target image is rendered at a hidden pose; the fit starts from a perturbed
pose (translation off by 20% of the bunny's size, rotation off by 20 degrees)
and recovers it with torch.optim.Adam through torchigd.render.
``--camera`` perturbs and recovers the camera's pose instead (10% of the
bunny's size and 3 degrees about the camera's centre, so that the bunny stays
in view). ``--wall`` puts a lit wall behind the bunny, which receives its
shadow: the interior term alone is then biased, and the default
``terms="auto"`` adds the occlusion and shadow boundary terms
(``--terms interior`` shows the difference).

Writes out/pose_fit.png (target | start | current | final, and |final - target|)
and out/pose_fit_curves.png (loss and pose errors per iteration), and prints
``final: translation_error=... rotation_error_deg=...`` (translation error as a
fraction of the bunny's size).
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


def fit(args):
    mesh, cam, lights = bunny_scene(args.size)
    lo, hi = mesh.bounds()
    size = float(np.linalg.norm(hi - lo))
    meshes = [mesh, wall_behind(mesh)] if args.wall else [mesh]
    rng = np.random.default_rng(args.seed)
    t_key, r_key = ("camera_translation", "camera_rotation") if args.camera else ("translation", "rotation")
    true_t = torch.zeros(3, dtype=F64)
    true_r = torch.tensor([0.0, 0.3, 0.0], dtype=F64) if not args.camera else torch.zeros(3, dtype=F64)
    # the camera turns about its own centre: 20 degrees would leave the bunny out of view
    dt, dr = perturbation(size, rng, 0.2, 20.0) if not args.camera else perturbation(size, rng, 0.1, 3.0)
    def pose(t, r):
        """params for the bunny's (or the camera's) pose; the wall stays put."""
        if args.camera or not args.wall:
            return {t_key: t, r_key: r}
        return {t_key: torch.stack([t, torch.zeros_like(t)]), r_key: torch.stack([r, torch.zeros_like(r)])}

    with torch.no_grad():
        target = torchigd.render(meshes, cam, pose(true_t, true_r), lights=lights, spp=args.target_spp, seed=12345)
    # optimise in units of the bunny's size (translation) and radians (rotation)
    t_hat = ((true_t + dt) / size).clone().requires_grad_(True)
    r_hat = torchigd.axis_angle_to_matrix(dr) @ torchigd.axis_angle_to_matrix(true_r)
    r_var = torch.tensor(_matrix_to_axis_angle(r_hat), dtype=F64, requires_grad=True)
    opt = torch.optim.Adam([t_hat, r_var], lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=args.iters, eta_min=args.lr * 0.05)

    def render_at(t, r, spp, seed):
        return torchigd.render(meshes, cam, pose(t * size, r), lights=lights, spp=spp, seed=seed, terms=args.terms)

    with torch.no_grad():
        start = render_at(t_hat, r_var, args.target_spp, 1)
    history = []
    snapshots = {}
    t0 = time.perf_counter()
    bar = tqdm(range(args.iters), desc="pose fit", unit="it", disable=args.quiet)
    for it in bar:
        opt.zero_grad()
        img = render_at(t_hat, r_var, args.spp, it)
        loss = ((img - target) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            t_err = float((t_hat * size - true_t).norm()) / size
            r_err = rotation_angle_deg(torchigd.axis_angle_to_matrix(r_var), torchigd.axis_angle_to_matrix(true_r))
        history.append((float(loss.detach()), t_err, r_err))
        bar.set_postfix(loss=f"{float(loss.detach()):.2e}", t_err=f"{t_err:.4f}", r_err=f"{r_err:.2f}deg")
        if it == args.iters // 4:
            snapshots["current"] = img.detach()
    elapsed = time.perf_counter() - t0
    with torch.no_grad():
        final = render_at(t_hat, r_var, args.target_spp, 2)
    return dict(target=target, start=start, current=snapshots.get("current", final), final=final,
                snapshot_iter=args.iters // 4,
                history=np.array(history), elapsed=elapsed,
                mode=("camera" if args.camera else "object") + (" (wall)" if args.wall else ""))


def _matrix_to_axis_angle(R):
    R = R.detach().numpy()
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
    if angle < 1e-12:
        return [0.0, 0.0, 0.0]
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(angle))
    return (axis * angle).tolist()


def save_figures(res, out):
    from PIL import Image

    os.makedirs(out, exist_ok=True)
    exposure = 1.0 / max(float(res["target"].max()), 1e-12)
    tiles = [torchigd.io.to_srgb8(res[k], exposure) for k in ("target", "start", "current", "final")]
    diff = (res["final"] - res["target"]).abs()
    tiles.append(torchigd.io.to_srgb8(diff, 4 * exposure))
    gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    strip = np.concatenate(sum(([t, gap] for t in tiles), [])[:-1], axis=1)
    labelled = np.full((strip.shape[0] + 14, strip.shape[1], 3), 255, np.uint8)
    labelled[14:] = strip
    img = Image.fromarray(labelled)
    from PIL import ImageDraw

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
        ax[0].semilogy(h[:, 0]); ax[0].set(title="loss (MSE)", xlabel="iteration")
        ax[1].semilogy(h[:, 1]); ax[1].axhline(0.01, ls="--", c="gray")
        ax[1].set(title="translation error / size", xlabel="iteration")
        ax[2].semilogy(h[:, 2]); ax[2].axhline(1.0, ls="--", c="gray")
        ax[2].set(title="rotation error (deg)", xlabel="iteration")
        fig.tight_layout()
        fig.savefig(os.path.join(out, "pose_fit_curves.png"), dpi=100)
        plt.close(fig)
    except ImportError:
        pass


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--camera", action="store_true", help="recover a perturbed camera pose instead of the object's")
    ap.add_argument("--wall", action="store_true", help="a lit wall behind the bunny (boundary terms needed)")
    ap.add_argument("--terms", default="auto", choices=["auto", "interior", "all"], help="gradient terms (render's terms)")
    ap.add_argument("--size", type=int, default=128, help="image width and height")
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel per iteration")
    ap.add_argument("--target-spp", type=int, default=128)
    ap.add_argument("--iters", type=int, default=None,
                    help="default 200; 400 with --camera (a sideways camera shift and a small turn look alike "
                         "for a distant object, and Adam needs longer to walk along that valley)")
    ap.add_argument("--lr", type=float, default=None, help="Adam's learning rate (default 0.02; 0.05 with --camera)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the perturbation")
    ap.add_argument("--out", default="out")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.iters is None:
        args.iters = 400 if args.camera else 200
    if args.lr is None:
        args.lr = 0.05 if args.camera else 0.02
    res = fit(args)
    save_figures(res, args.out)
    t_err, r_err = res["history"][-1, 1], res["history"][-1, 2]
    print(f"{res['mode']} pose, {args.size}x{args.size}, {args.spp} spp, {args.iters} iterations in "
          f"{res['elapsed']:.1f} s -> {args.out}/pose_fit.png, {args.out}/pose_fit_curves.png")
    print(f"final: translation_error={t_err:.4f} rotation_error_deg={r_err:.3f}")
    return res


if __name__ == "__main__":
    main()
