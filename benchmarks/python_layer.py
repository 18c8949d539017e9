"""What the Python layer around the kernels costs a small render step, against the least any layer could.

A pose-fit step at 64² (render, loss mean(img²), backward to translation and rotation) is
timed three ways, interleaved in one process:
 1. "render": torchigd.render and loss.backward(), as a user calls them;
 2. "kernels alone": a bare torch.autograd.Function that calls the same two kernels
    (render_image, render_gradient) on arrays, Settings, Looks and BVHs made once, and per
    step only converts the pose (Rodrigues in C++, as render does) and returns the image:
    no argument checks, no params resolution, no kept-hit bookkeeping, no error paths.
    Its gradients are checked equal to render's, bit for bit, so it runs the same kernels on
    the same inputs; its time is a floor for any Python layer with torch autograd on top;
 3. the kernels' own time inside "render" (the two calls timed where render makes them).
It prints per mesh and terms the minima in ms, the ratio render / kernels alone (the part of a
step the layer's checks and bookkeeping take), and both as ratios to the bare-Embree probe of
speed.py (its goal for a forward+backward: <= 2.5). A development tool: it writes nothing.
    python benchmarks/python_layer.py [--size 64] [--reps 60]
"""
import argparse
import time

import numpy as np
import torch

import torchigd
from common import bare_embree, fandisk_scene, interleaved_runs, scaled_bunny_scene, spot_scene
from torchigd import _op
from torchigd.params import resolve
from torchigd.rendering import _cameras, _config


def kernels_alone(mesh, cam, lights, terms, size):
    """A step that calls render's two kernels with what does not change made once (see the module docstring)."""
    T = _op._tracer()
    t0, w0 = torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)
    cams, _ = _cameras(cam)
    r = resolve({"translation": t0, "rotation": w0}, [mesh], lights, cams)
    config = _config([mesh], lights, cams, ("rgb",), 16, "gaussian", None, terms, 4.0, r.dtype, r.mesh_grad)
    needs = [k in ("R", "t") for k in _op.TENSORS] + [False] * 2
    call = _op._Call(config, 0, [x.detach() for x in r.tensors], r.textures, r.vertex_colors, needs=needs)
    bvhs, arrays = call.bvhs(), dict(call.arrays())
    forward_settings, backward_settings = call.settings(False), call.settings(True)
    looks, grad_looks = call.looks(), call.looks(grads=True)
    budget = int(_op.SAMPLE_CACHE_MB * 2**20)

    class Step(torch.autograd.Function):
        @staticmethod
        def forward(ctx, t, w):
            R, J = T.rodrigues(w.detach().numpy())
            arrays["R"] = R.reshape(1, 1, 3, 3)
            arrays["t"] = t.detach().numpy().astype(np.float64).reshape(1, 1, 3)
            img, _, cache, _, _ = T.render_image(bvhs, forward_settings, arrays, looks, budget, True)
            ctx.cache, ctx.J = cache, J
            return torch.from_numpy(img).reshape(size, size, 3)

        @staticmethod
        def backward(ctx, g):
            g64 = np.ascontiguousarray(g.numpy(), dtype=np.float64).reshape(1, 1, size, size, 3)
            grads, _ = T.render_gradient(bvhs, backward_settings, arrays, grad_looks, g64, ctx.cache)
            gR = torch.from_numpy(grads["R"]).reshape(3, 3)
            gw = (torch.from_numpy(ctx.J).reshape(3, 3, 3) * gR[..., None]).sum((0, 1))
            return torch.from_numpy(grads["t"]).reshape(3).float(), gw.float()

    return Step.apply


class KernelClock:
    """Times render_image and render_gradient where render calls them (their sum per step, in seconds)."""

    def __init__(self):
        self.tracer, self.spent = _op._tracer(), 0.0

    def __getattr__(self, name):
        f = getattr(self.tracer, name)
        if name not in ("render_image", "render_gradient"):
            return f

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                self.spent += time.perf_counter() - start
        return timed


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--reps", type=int, default=60)
    a = ap.parse_args()
    scenes = [("bunny x10", scaled_bunny_scene), ("Spot", spot_scene), ("fandisk", fandisk_scene)]
    print(f"{a.size}², 16 spp, one point light; minima of {a.reps} interleaved steps (ms)")
    print("mesh | terms | probe | render | kernels alone | kernels inside render | render / kernels alone | "
          "render / probe | kernels alone / probe")
    clock = KernelClock()
    for name, make in scenes:
        scene = make(a.size)
        if scene is None:
            continue
        mesh, cam, lights, _ = scene
        for terms in ("interior", "auto"):
            t, w = torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)
            bare = kernels_alone(mesh, cam, lights, terms, a.size)

            def render_step():
                img = torchigd.render(mesh, cam, {"translation": t, "rotation": w}, lights=lights, spp=16,
                                      terms=terms)
                img.square().mean().backward()

            def bare_step():
                bare(t, w).square().mean().backward()

            def kernels_in_render():
                clock.spent = 0.0
                render_step()
                return clock.spent

            grads = []
            for step in (render_step, bare_step):
                t.grad = w.grad = None
                step()
                grads.append((t.grad.clone(), w.grad.clone()))
            if not all(torch.equal(x, y) for x, y in zip(*grads)):
                raise RuntimeError(f"{name}, {terms}: the kernels-alone step's gradients differ from render's")
            runs = interleaved_runs({"render": render_step, "bare": bare_step,
                                     "probe": bare_embree(mesh, cam, lights, 16)}, a.reps)
            tracer = _op._tracer
            _op._tracer = lambda: clock  # the kernels' time inside render, in runs of their own
            try:
                inside = min(kernels_in_render() for _ in range(a.reps))
            finally:
                _op._tracer = tracer
            r, b, p = (runs[k].min() * 1e3 for k in ("render", "bare", "probe"))
            print(f"{name} | {terms} | {p:.2f} | {r:.2f} | {b:.2f} | {inside * 1e3:.2f} | {r / b:.2f} | {r / p:.2f} | "
                  f"{b / p:.2f}", flush=True)


if __name__ == "__main__":
    main()
