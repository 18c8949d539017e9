"""render, trace, shade and gradient_image: the differentiable entry points.

``render`` is ``shade(trace(...))`` in effect: the samples are traced at the
current pose, and the image, its backward (reverse mode) and its jvp (forward
mode) are the estimator R(t; t0) of METHOD.md section 3 and its exact
derivatives. ``render`` re-traces the same samples (same seed) in the
backward instead of storing them; ``trace`` stores them so that ``shade`` can
evaluate R(t; t0) away from t0 (used by gradcheck).
"""
from __future__ import annotations

import warnings

import numpy as np
import torch

from . import _checks
from .camera import Camera
from .params import F64, Resolved, resolve, split_batch
from .scene import as_light_list, as_mesh_list
from .terms import check_terms, choose, differentiated

FILTERS = {"box": 0, "tent": 1, "gaussian": 2}

# Numerical guards (README, "Limits and guarantees"); module constants so that
# tests can measure their bias.
GRAZING_COS = 1e-3      # |cos| of the view angle below which the area Jacobian is clamped
LIGHT_RMIN_REL = 1e-4   # light distance clamp, relative to the size of the mesh hit
RAY_EPS_REL = 1e-6      # shadow-ray offset, relative to the size of the mesh hit (plus float32 rounding)
# A render that may be differentiated keeps its hits for the backward/jvp up
# to this budget; bands beyond it are re-traced. Memory stays bounded at any spp.
SAMPLE_CACHE_MB = 128


def _tracer():
    from . import _tracer as t

    return t


def _settings_args(meshes, camera, spp, seed, filter, background, threads) -> dict:
    """Validates the render options (once per call) into the C++ Settings' arguments."""
    if not isinstance(camera, Camera):
        raise TypeError(f"cam: expected a torchigd.Camera, got {type(camera).__name__}")
    spp = _checks.positive_int(spp, "spp", _checks.MAX_SPP)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    if not isinstance(filter, str) or filter not in FILTERS:
        raise ValueError(f"filter: expected one of {sorted(FILTERS)}, got {filter!r}")
    background = _checks.bounded(_checks.rgb(background, "background"), "background", _checks.MAX_RADIOMETRIC)
    threads = 0 if threads is None else _checks.positive_int(threads, "threads")
    return dict(
        width=camera.width, height=camera.height, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy,
        filter=FILTERS[filter], spp=spp, seed=int(seed) & (2**64 - 1), background=background,
        pivots=np.stack([m.pivot for m in meshes]), mesh_size=[m.size for m in meshes], light_rmin_rel=LIGHT_RMIN_REL,
        ray_eps_rel=RAY_EPS_REL, grazing_cos=GRAZING_COS, threads=threads,
    )


def _make_settings(args: dict, choice=None, edge_spp=4.0):
    """The C++ Settings from validated arguments; ``choice`` (a terms.TermChoice) switches the boundary terms on."""
    return _tracer().Settings(
        **args, primary_edges=bool(choice and choice.primary), shadow_edges=bool(choice and choice.shadow),
        edge_spp=float(edge_spp), primary_meshes=_mask(choice.primary_meshes if choice else None),
        shadow_meshes=_mask(choice.shadow_meshes if choice else None),
        intersection_pairs=[i for pair in (choice.intersections if choice else []) for i in pair],
    )


def _settings(meshes, camera, spp, seed, filter, background, threads, choice=None, edge_spp=4.0):
    """Validated C++ Settings in one step (trace, explain, the benchmarks)."""
    return _make_settings(_settings_args(meshes, camera, spp, seed, filter, background, threads), choice, edge_spp)


def _mask(flags):
    """Per-mesh flags for the C++ Settings; an empty list means every mesh."""
    return [] if flags is None else [1 if f else 0 for f in flags]


def _paramset(tensors):
    R, t, albedo, light_pos, light_I, cam_R, cam_t = (x.detach().numpy() for x in tensors)
    return _tracer().ParamSet(
        meshes=R.shape[0], lights=light_pos.shape[0], R=R, t=t, albedo=albedo, light_pos=light_pos,
        light_I=light_I, cam_R=cam_R, cam_t=cam_t,
    )


def _tangents(tangents, primals):
    return tuple(torch.zeros_like(p) if d is None else d.to(F64) for d, p in zip(tangents, primals))


class _Retrace:
    """Samples traced at the evaluated pose (render). The forward keeps its
    hits (up to SAMPLE_CACHE_MB) when a backward or jvp may follow; the rest
    are re-traced with the same seed."""

    def __init__(self, bvhs, settings, cache_share=1.0):
        self.bvhs, self.settings = bvhs, settings
        self.cache_share = cache_share  # of SAMPLE_CACHE_MB: the elements of a batch split it
        self.cache = None

    def image(self, p, keep=False, float32=False):
        budget = int(SAMPLE_CACHE_MB * 2**20 * self.cache_share) if keep else 0
        img, self.cache = _tracer().render_image(self.bvhs, self.settings, p, budget, float32)
        return img

    def gradient(self, p, g):
        return _tracer().render_gradient(self.bvhs, self.settings, p, g, self.cache)

    def tangent(self, p, d):
        return _tracer().render_tangent(self.bvhs, self.settings, p, d, self.cache)


class _Stored:
    """Samples traced once and attached to their meshes (shade)."""

    def __init__(self, records, settings):
        self.records, self.settings = records, settings

    def image(self, p, keep=False, float32=False):
        img = _tracer().shade_image(self.records, self.settings, p)
        return img.astype(np.float32) if float32 else img

    def gradient(self, p, g):
        return _tracer().shade_gradient(self.records, self.settings, p, g)

    def tangent(self, p, d):
        return _tracer().shade_tangent(self.records, self.settings, p, d)


_GRAD_KEYS = ("R", "t", "albedo", "light_pos", "light_I", "cam_R", "cam_t")


class _EstimatorFunction(torch.autograd.Function):
    """The estimator as an autograd Function of the float64 scene tensors:
    (R, t, albedo, light_pos, light_I, cam_R, cam_t) -> (H, W, 3) image."""

    @staticmethod
    def forward(ctx, samples, box_filter, float32, *tensors):
        """float32: return the image in float32 (accumulated in float64 all the same)."""
        ctx.samples = samples
        ctx.box_filter = box_filter
        ctx.out_dtype = torch.float32 if float32 else F64
        ctx.save_for_backward(*tensors)
        ctx.save_for_forward(*tensors)
        may_differentiate = any(ctx.needs_input_grad[3:]) or _forward_ad_active()
        return torch.from_numpy(samples.image(_paramset(tensors), keep=may_differentiate, float32=float32))

    @staticmethod
    def backward(ctx, grad_image):
        tensors = ctx.saved_tensors
        _warn_box(ctx.box_filter)
        g = np.ascontiguousarray(grad_image.detach().to(F64).cpu().numpy())
        if not np.all(np.isfinite(g)):
            raise ValueError("grad_output: the gradient flowing into render contains NaN or Inf")
        grads = ctx.samples.gradient(_paramset(tensors), g)
        for k in _GRAD_KEYS:
            if not np.all(np.isfinite(grads[k])):
                raise ValueError(f"params: the gradient of {k} overflowed float64 (scene values too extreme)")
        out = [torch.from_numpy(grads[k]) if need else None for k, need in zip(_GRAD_KEYS, ctx.needs_input_grad[3:])]
        return (None, None, None, *out)

    @staticmethod
    def jvp(ctx, _samples, _box, _float32, *tangents):
        tensors = ctx.saved_tensors
        _warn_box(ctx.box_filter)
        d = _paramset(_tangents(tangents, tensors))
        return torch.from_numpy(ctx.samples.tangent(_paramset(tensors), d)).to(ctx.out_dtype)


def _forward_ad_active() -> bool:
    import torch.autograd.forward_ad as fwAD

    return getattr(fwAD, "_current_level", 0) >= 0


_box_warned = False


def _warn_box(is_box):
    global _box_warned
    if is_box and not _box_warned:
        _box_warned = True
        warnings.warn(
            "filter='box' has zero derivative inside its support, so interior gradients miss the motion of "
            "samples across pixel borders (silhouettes, sub-pixel motion); use filter='gaussian' or 'tent' "
            "for gradients.",
            stacklevel=3,
        )


def _finish(image: torch.Tensor, r: Resolved) -> torch.Tensor:
    out = image.to(device=r.device, dtype=r.dtype)
    if not bool(torch.isfinite(out.detach()).all()):
        top = float(image.detach().abs().max())
        raise ValueError(f"params: the image (largest value {top:.3g}) does not fit in {r.dtype}; "
                         "use float64 params or dimmer lights")
    return out


def render(meshes, cam, params=None, *, lights=(), spp=16, seed=0, filter="gaussian", background=0.0,
           threads=None, terms="auto", edge_spp=4.0) -> torch.Tensor:
    """Renders ``meshes`` seen by ``cam``; differentiable with respect to ``params``.

    Args:
        meshes: a Mesh or trimesh.Trimesh, or a list of them.
        cam: a Camera.
        params: dict of tensors (see torchigd.params): "translation", "rotation", camera and light keys.
        lights: PointLight or list of them.
        spp: samples per pixel (more: less noise, linear cost).
        seed: the same seed gives the same image and gradients, bit for bit, on any thread count.
        filter: "gaussian" (default, sigma 0.5 px, radius 2), "tent" (radius 1) or "box" (1 pixel).
        background: radiance of rays that hit nothing, scalar or RGB.
        threads: worker threads (default: all cores).
        terms: gradient terms: "auto" (default: the boundary terms a scene needs, see
            ``torchigd.explain``), "interior" (interior term only), "primary" or "shadow"
            (interior plus occlusion or shadow boundaries), or "all".
        edge_spp: boundary-term samples per pixel of edge length (cost of the backward only;
            the image does not depend on it).

    Returns:
        (H, W, 3) linear radiance, row 0 at the top, in the dtype and on the device of ``params``;
        (B, H, W, 3) for batched params (every element with the same seed: common random numbers).
    """
    meshes = as_mesh_list(meshes)
    lights = as_light_list(lights)
    terms = check_terms(terms)
    edge_spp = _checks.non_negative_float(edge_spp, "edge_spp", _checks.MAX_SPP)
    args = _settings_args(meshes, cam, spp, seed, filter, background, threads)
    bvhs = [m.bvh for m in meshes]

    def one(p, batch_size):
        r = resolve(p, meshes, lights, cam)
        settings = _make_settings(args, choose_terms(terms, meshes, lights, r), edge_spp)
        samples = _Retrace(bvhs, settings, cache_share=1.0 / batch_size)
        return _finish(_EstimatorFunction.apply(samples, filter == "box", r.dtype == torch.float32, *r.tensors()), r)

    return _over_batch(one, params, meshes, lights)


def choose_terms(terms, meshes, lights, r: Resolved, moving=None):
    """The boundary terms of one render: terms.choose on the resolved tensors. ``moving``: the
    resolved keys treated as differentiated (default: those a gradient will flow through)."""
    if moving is None:
        moving = {k for k, x in zip(_GRAD_KEYS, r.tensors()) if differentiated(x)}
    arrays = [x.detach().numpy() for x in (r.R, r.t, r.light_pos)]
    return choose(terms, meshes, lights, r.cam_t.detach().numpy(), arrays, moving)


def _over_batch(one, params, meshes, lights):
    """one(params, batch_size) for unbatched params; stacked over the batch
    otherwise. The meshes' BVHs are shared and each element uses all cores."""
    B, items = split_batch(params, len(meshes), len(lights))
    if B is None:
        return one(items[0], 1)
    return torch.stack([one(p, B) for p in items])


class Samples:
    """Samples traced once at a pose t0 (``torchigd.trace``); ``shade``
    evaluates the estimator R(t; t0) with them attached to their meshes."""

    def __init__(self, records, settings, meshes, lights, camera, filter, spp):
        self.records = records
        self.spp = spp
        self.settings = settings
        self.meshes = meshes
        self.lights = lights
        self.camera = camera
        self.filter = filter

    def __len__(self):
        return len(self.records)

    def __repr__(self):
        return f"Samples({len(self)} hits, {self.camera.width}x{self.camera.height}, spp={self.spp})"

    @property
    def hit_points(self) -> np.ndarray:
        """(N, 3) rest-frame hit points of the recorded samples."""
        return self.records.x_rest

    @property
    def hit_mesh(self) -> np.ndarray:
        return self.records.mesh


def trace(meshes, cam, params=None, *, lights=(), spp=16, seed=0, filter="gaussian", background=0.0,
          threads=None) -> Samples:
    """Traces the samples of a render once (no gradient) and keeps those that hit a mesh."""
    meshes = as_mesh_list(meshes)
    lights = as_light_list(lights)
    settings = _settings(meshes, cam, spp, seed, filter, background, threads)
    if split_batch(params, len(meshes), len(lights))[0] is not None:
        raise ValueError("params: trace takes unbatched params (trace each batch element on its own)")
    r = resolve(params, meshes, lights, cam)
    records = _tracer().trace_records([m.bvh for m in meshes], settings, _paramset(r.tensors()))
    return Samples(records, settings, meshes, lights, cam, filter, spp)


def shade(samples: Samples, params=None) -> torch.Tensor:
    """Evaluates the traced samples at ``params``: METHOD.md's R(t; t0).

    At the traced params it equals ``render``; away from them the samples move
    with their meshes (and the camera). Its derivatives are the interior term
    only (the boundary terms are not derivatives of R(t; t0)). Differentiable, including in float64,
    so ``torch.autograd.gradcheck`` can check the backward exactly.
    """
    if not isinstance(samples, Samples):
        raise TypeError(f"samples: expected the result of torchigd.trace, got {type(samples).__name__}")
    stored = _Stored(samples.records, samples.settings)

    def one(p, _batch_size):
        r = resolve(p, samples.meshes, samples.lights, samples.camera)
        return _finish(_EstimatorFunction.apply(stored, samples.filter == "box", r.dtype == torch.float32,
                                                *r.tensors()), r)

    return _over_batch(one, params, samples.meshes, samples.lights)


def gradient_image(meshes, cam, params, wrt="translation", direction=None, **render_kwargs) -> torch.Tensor:
    """dI/dp along ``direction`` (forward mode): an (H, W, 3) gradient image.

    Args:
        params: dict of tensors, as for render.
        wrt: the params key to differentiate (it must be in ``params``).
        direction: tangent of the same shape as ``params[wrt]`` (default: ones).
        render_kwargs: lights, spp, seed, filter, background, threads.
    """
    import torch.autograd.forward_ad as fwAD

    if not isinstance(params, dict) or wrt not in params:
        raise ValueError(f"wrt: {wrt!r} must be a key of params (got keys {list(params or {})})")
    primal = _checks.finite_tensor(params[wrt], f"params[{wrt!r}]")
    tangent = torch.ones_like(primal) if direction is None else _checks.finite_tensor(direction, "direction")
    if tangent.shape != primal.shape:
        raise ValueError(f"direction: expected shape {tuple(primal.shape)} like params[{wrt!r}], got {tuple(tangent.shape)}")
    with fwAD.dual_level():
        dual = dict(params)
        dual[wrt] = fwAD.make_dual(primal.detach(), tangent.to(primal.dtype))
        image = render(meshes, cam, dual, **render_kwargs)
        return fwAD.unpack_dual(image).tangent
