"""Finite-difference references for the true image derivative: central
differences of independent renders with common random numbers (the same
seed on both sides), as METHOD.md section 5 prescribes for judging gradients.
Used by the tests, the examples and the benchmarks."""
import math

import numpy as np
import torch

from .rendering import render

F64 = torch.float64


def pixel_world_size(cam, distance):
    """World length of one pixel at `distance` in front of the camera."""
    return distance / cam.fx


def scalar_fd(meshes, cam, lights, key, direction, h, weight, spp, seeds, base=None, **kw):
    """Per-seed central differences of sum(weight * I) along `direction` of params[key]."""
    base = {} if base is None else dict(base)
    zero = base.get(key, torch.zeros_like(direction))
    out = []
    for s in seeds:
        vals = []
        for sign in (1, -1):
            p = dict(base)
            p[key] = zero + sign * h * direction
            vals.append(float((render(meshes, cam, p, lights=lights, spp=spp, seed=s, **kw).double()
                               * weight).sum()))
        out.append((vals[0] - vals[1]) / (2 * h))
    return np.array(out)


def scalar_grad(meshes, cam, lights, key, direction, weight, spp, seeds, base=None, **kw):
    """Per-seed gradients of sum(weight * I) along `direction` (reverse mode; render's terms, default auto)."""
    base = {} if base is None else dict(base)
    out = []
    for s in seeds:
        v = base.get(key, torch.zeros_like(direction)).clone().to(F64).requires_grad_(True)
        p = dict(base)
        p[key] = v
        (render(meshes, cam, p, lights=lights, spp=spp, seed=s, **kw) * weight).sum().backward()
        out.append(float((v.grad * direction).sum()))
    return np.array(out)


def agree(grads, fds, rel=0.05, k=3.0):
    """Within k standard errors (over seeds) plus rel of the reference."""
    se = math.sqrt(grads.var(ddof=1) / len(grads) + fds.var(ddof=1) / len(fds))
    diff = abs(grads.mean() - fds.mean())
    return diff <= k * se + rel * abs(fds.mean()), diff, se


def image_fd(meshes, cam, lights, key, direction, h, spp, seeds, base=None, **kw):
    base = {} if base is None else dict(base)
    zero = base.get(key, torch.zeros_like(direction))
    acc = 0
    for s in seeds:
        ims = []
        for sign in (1, -1):
            p = dict(base)
            p[key] = zero + sign * h * direction
            ims.append(render(meshes, cam, p, lights=lights, spp=spp, seed=s, **kw).double().numpy())
        acc = acc + (ims[0] - ims[1]) / (2 * h)
    return acc / len(seeds)


def box3(a):
    """3x3 box smoothing (edge-padded) of an (H, W, C) image."""
    p = np.pad(a, ((1, 1), (1, 1), (0, 0)), mode="edge")
    return sum(p[i:i + a.shape[0], j:j + a.shape[1]] for i in range(3) for j in range(3)) / 9


def rel_l1(a, ref):
    return float(np.abs(a - ref).sum() / np.abs(ref).sum())
