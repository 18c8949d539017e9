"""render, trace, shade and gradient_image: the differentiable entry points.

``render`` is ``shade(trace(...))`` in effect: the samples are traced at the
current pose, and the image, its backward (reverse mode) and its jvp (forward
mode) are the estimator R(t; t0) of METHOD.md section 3 and its exact
derivatives, plus the boundary terms the scene needs (``torchigd.explain``).
The forward keeps its hits for the backward within ``SAMPLE_CACHE_MB`` (all
renders together; the backward frees them) and re-traces the rest with the
same seed, bit-identically. ``trace`` stores samples so that ``shade`` can
evaluate R(t; t0) away from t0 (used by gradcheck).
"""
from __future__ import annotations

import functools
import warnings

import numpy as np
import torch

from . import _checks, _op
from ._op import FILTERS, OUTPUTS, SAMPLERS, Config
from .camera import Camera
from .params import _is_transformed, resolve
from .scene import as_light_list, as_mesh_list
from .terms import check_terms

# kept importable from here (tests and benchmarks measure their effect)
from ._op import GRAZING_COS, LIGHT_RMIN_REL, RAY_EPS_REL, SAMPLE_CACHE_MB  # noqa: F401


def _cameras(cam):
    """(list of Camera, whether a list was given)."""
    if isinstance(cam, Camera):
        return [cam], False
    if isinstance(cam, (list, tuple)) and cam and all(isinstance(c, Camera) for c in cam):
        first = cam[0]
        for i, c in enumerate(cam):
            if (c.width, c.height) != (first.width, first.height):
                raise ValueError(f"cam[{i}]: every camera of a call needs the same resolution, "
                                 f"{c.width}x{c.height} differs from {first.width}x{first.height}")
        return list(cam), True
    if isinstance(cam, (list, tuple)):
        bad = next((i for i, c in enumerate(cam) if not isinstance(c, Camera)), None)
        if not cam:
            raise ValueError("cam: expected a Camera or a non-empty list of them")
        raise TypeError(f"cam[{bad}]: expected a torchigd.Camera, got {type(cam[bad]).__name__}")
    raise TypeError(f"cam: expected a torchigd.Camera or a list of them, got {type(cam).__name__}")


def _outputs(outputs) -> tuple:
    if outputs is None:
        return ("rgb",)
    if isinstance(outputs, str):
        outputs = (outputs,)
    if not isinstance(outputs, (list, tuple)) or not outputs:
        raise TypeError(f"outputs: expected a tuple of names from {list(OUTPUTS)}, got {outputs!r}")
    for o in outputs:
        if o not in OUTPUTS:
            raise ValueError(f"outputs: unknown output {o!r}; expected some of {list(OUTPUTS)}")
    if len(set(outputs)) != len(outputs):
        raise ValueError(f"outputs: {list(outputs)} names an output twice")
    return tuple(o for o in OUTPUTS if o in outputs)  # the kernels' order


def _seed(seed) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**64:
        raise ValueError(f"seed: expected an integer in [0, 2**64), got {seed!r}")
    seed = int(seed)
    return seed - 2**64 if seed >= 2**63 else seed  # the kernels take int64: the same 64 bits


def _config(meshes, lights, cams, outputs, spp, filter, threads, terms, edge_spp, dtype, mesh_grad, records=0,
            sampler="mirrored"):
    key = (tuple(m._uid for m in meshes), tuple(l.kind for l in lights), cams[0].width, cams[0].height, outputs, spp,
           filter, threads, terms, edge_spp, dtype, tuple(mesh_grad), records, sampler)
    try:
        hash(key)
    except TypeError:  # an unhashable argument: checked (and refused) without the cache
        return _make_config.__wrapped__(*key)
    return _make_config(*key)


@functools.lru_cache(maxsize=256, typed=True)  # typed: spp=True must not find spp=1's config
def _make_config(mesh_ids, light_kinds, width, height, outputs, spp, filter, threads, terms, edge_spp, dtype,
                 mesh_grad, records, sampler):
    """The Config of a call, checked; kept, since a render loop asks for the same one every step."""
    spp = _checks.positive_int(spp, "spp", _checks.MAX_SPP)
    if not isinstance(filter, str) or filter not in FILTERS:
        raise ValueError(f"filter: expected one of {sorted(FILTERS)}, got {filter!r}")
    if not isinstance(sampler, str) or sampler not in SAMPLERS:
        raise ValueError(f"sampler: expected one of {sorted(SAMPLERS)}, got {sampler!r}")
    threads = 0 if threads is None else _checks.positive_int(threads, "threads")
    return Config(mesh_ids, light_kinds, width, height, spp, FILTERS[filter], outputs, threads, check_terms(terms),
                  _checks.non_negative_float(edge_spp, "edge_spp", _checks.MAX_SPP), str(dtype).split(".")[-1],
                  records, mesh_grad, SAMPLERS[sampler])


def _may_differentiate(r) -> bool:
    from .params import _tracked

    return bool(r.direct) or any(_tracked(x) for x in r.inputs() if x.numel())


_warned = set()


def _warn_once(key, message, stacklevel=3):
    if key not in _warned:
        _warned.add(key)
        warnings.warn(message, stacklevel=stacklevel)


def _split(img, ids, config: Config, batched: bool, views: bool, device):
    """The kernels' (B, V, H, W, C) image as the user's tensor or dict of outputs.

    Views, squeezes and one split only: their backward passes reshape or concatenate the
    gradient, where indexing (img[0], img[..., c]) would fill a zero image per output and copy."""
    dims = tuple(d for d, kept in ((0, batched), (1, views)) if not kept)
    if dims:  # one squeeze (one autograd node)
        img, ids = img.squeeze(dims), (ids.squeeze(dims) if ids.numel() else ids)
    names = [o for o in config.outputs if o in _op.CHANNELS]
    sizes = [_op.CHANNELS[o] for o in names]
    parts = img.split(sizes, dim=-1) if len(sizes) > 1 else (img,)
    out = {o: (x if n > 1 else x.squeeze(-1)).to(device) for o, n, x in zip(names, sizes, parts)}
    if ids.numel():
        out["mesh_id"], out["face_id"] = ids[..., 0].to(device), ids[..., 1].to(device)
    return out


def render(meshes, cam, params=None, *, lights=(), spp=16, seed=0, filter="gaussian", background=0.0,
           threads=None, terms="auto", edge_spp=4.0, outputs=None, sampler="mirrored"):
    """Renders ``meshes`` seen by ``cam``; differentiable with respect to ``params`` and ``background``.

    Args:
        meshes: a Mesh or trimesh.Trimesh, or a list of them.
        cam: a Camera, or a list of cameras of one resolution (one image per view, one call).
        params: dict of tensors (see torchigd.params): poses, camera, intrinsics, lights, albedo, textures.
        lights: a PointLight, DirectionalLight or AmbientLight, or a list of them.
        spp: samples per pixel (more: less noise, linear cost).
        seed: in [0, 2**64); the same seed gives the same image and gradients, bit for bit, on any thread count.
        filter: "gaussian" (default, sigma 0.5 px, radius 2), "tent" (radius 1) or "box" (1 pixel).
        background: radiance of rays that hit nothing, scalar or RGB (a tensor may require grad).
        threads: worker threads (default: all cores).
        terms: gradient terms: "auto" (default: the boundary terms a scene needs, see
            ``torchigd.explain``), "interior" (interior term only), "primary" or "shadow"
            (interior plus occlusion or shadow boundaries), or "all".
        edge_spp: boundary-term samples per pixel of edge length (cost of the backward only).
        outputs: None for the rgb image alone, or a tuple of "rgb", "mask", "depth", "normal",
            "uv", "mesh_id", "face_id": then a dict of them, all from the same samples.
        sampler: where a pixel's samples lie: "mirrored" (default: points of a randomly shifted
            rank-1 lattice, each with its three reflections about the pixel centre, so the
            filter-motion noise of gradients mostly cancels within each group of four; best with
            spp a multiple of 4) or "lattice" (the lattice alone: a less noisy image below 8 spp,
            noisier gradients). Both are unbiased; benchmarks/results_sampler.md measures them.

    Returns:
        (H, W, 3) linear radiance, row 0 at the top, in the promoted dtype of ``params`` (see
        torchigd.params) on its device; a leading (V,) for a list of cameras and (B,) for
        batched params. With ``outputs``: a dict name -> tensor, (..., H, W, 3) for rgb and normal,
        (..., H, W, 2) for uv, (..., H, W) for mask, depth (camera-space z) and the integer ids
        (-1 where the nearest sample missed).
    """
    meshes = as_mesh_list(meshes)
    lights = as_light_list(lights)
    cams, views = _cameras(cam)
    names = _outputs(outputs)
    seed = _seed(seed)
    r = resolve(params, meshes, lights, cams, background, direct=True)
    config = _config(meshes, lights, cams, names, spp, filter, threads, terms, edge_spp, r.dtype, r.mesh_grad,
                     sampler=sampler)
    keep = not r.constant and _may_differentiate(r)
    if keep and filter == "box":
        _warn_once("box", "filter='box' has zero derivative inside its support, so interior gradients miss the "
                   "motion of samples across pixel borders (silhouettes, sub-pixel motion); use filter='gaussian' "
                   "or 'tent' for gradients.")
    img, ids, _ = _op.apply(config, seed, keep, r.inputs(), kept=r.kept, direct=r.direct)
    if keep and not torch.compiler.is_compiling() and not _is_transformed(img):
        _warn_if_nothing_visible(img, r, config)
    out = _split(img, ids, config, r.batched, views, r.device)
    return out if outputs is not None else out["rgb"]


def _numpy(x):
    x = x.detach()
    return (x.float() if x.dtype == torch.bfloat16 else x).numpy()  # numpy has no bfloat16 (float32 holds it exactly)


def _warn_if_nothing_visible(img, r, config):
    if "nothing" in _warned:  # it warns once: after that the check is work for nothing
        return
    same = _op.background_only(img)  # the kernel's summary of this image, when it has one
    if same is None:
        # numpy on the image (see _op._forward_impl): no image-sized torch op, no OpenMP workers left spinning
        flat = _numpy(img)
        if "rgb" in config.outputs:  # the background rounded to the image's dtype, as its misses are
            bg = _numpy(r.tensors[8].cpu().to(img.dtype)).reshape(-1, 1, 1, 1, 3)
            same = bool((flat[..., :3] == bg).all())
        else:
            same = not flat.any()
    if same:
        # equal rgb cannot tell a mesh out of view from a visible one as dark as the background
        _warn_once("nothing", "render: every pixel equals the background, so the gradient is likely zero: no mesh "
                   "is visible (is the camera looking away, or the object out of the frame or behind the camera?), "
                   "or every visible surface is as dark as the background (are the lights off?)", stacklevel=4)


class Samples:
    """Samples traced once at a pose t0 (``torchigd.trace``); ``shade``
    evaluates the estimator R(t; t0) with them attached to their meshes.
    Memory: one 80-byte record per sample that hit a mesh (grows with spp,
    unlike render's, which is bounded)."""

    def __init__(self, records, meshes, lights, cams, views, config, seed, background):
        self.records = records
        self.meshes, self.lights, self.cameras, self.views = meshes, lights, cams, views
        self.config, self.seed, self.background = config, seed, background
        self.id = _op.register_records(self)

    @property
    def spp(self) -> int:
        return self.config.spp

    def __len__(self):
        return len(self.records)

    def __repr__(self):
        c = self.cameras[0]
        return f"Samples({len(self)} hits, {len(self.cameras)} view(s) of {c.width}x{c.height}, spp={self.spp})"

    @property
    def hit_points(self) -> np.ndarray:
        """(N, 3) rest-frame hit points of the recorded samples."""
        return self.records.x_rest

    @property
    def hit_mesh(self) -> np.ndarray:
        return self.records.mesh


def trace(meshes, cam, params=None, *, lights=(), spp=16, seed=0, filter="gaussian", background=0.0,
          threads=None, terms="interior", outputs=None, sampler="mirrored") -> Samples:
    """Traces the samples of a render once (no gradient) and keeps those that hit a mesh (see Samples).

    ``terms`` exists for the signature's sake and must be "interior": ``shade`` evaluates the
    interior estimator R(t; t0), whose exact derivatives are the interior term; the boundary terms
    are not derivatives of it and come with ``render``. The samples stay in memory while the
    result lives (it grows with spp)."""
    if terms != "interior":
        raise ValueError(f"terms: trace/shade evaluate the interior estimator only, expected 'interior', got "
                         f"{terms!r} (render computes the boundary terms)")
    meshes = as_mesh_list(meshes)
    lights = as_light_list(lights)
    cams, views = _cameras(cam)
    names = _outputs(outputs)
    seed = _seed(seed)
    r = resolve(params, meshes, lights, cams, background)
    if r.batched:
        raise ValueError("params: trace takes unbatched params (trace each batch element on its own)")
    config = _config(meshes, lights, cams, names, spp, filter, threads, "interior", 0.0, r.dtype, (), sampler=sampler)
    call = _op._Call(config, seed, r.tensors, r.textures, r.vertex_colors)
    records = _op._tracer().trace_records(call.bvhs(), call.settings(False), call.arrays(), call.looks())
    return Samples(records, meshes, lights, cams, views, config, seed, background)


def shade(samples: Samples, params=None, *, outputs=None):
    """Evaluates the traced samples at ``params``: METHOD.md's R(t; t0).

    At the traced params it equals ``render`` (without boundary terms); away
    from them the samples move with their meshes (and the cameras). Its
    derivatives are the interior term only (the boundary terms are not
    derivatives of R(t; t0)). Differentiable, including in float64 and under
    torch.func and torch.compile, so ``torch.autograd.gradcheck`` can check
    the backward exactly. ``outputs``: a subset of those traced (default: as traced).
    """
    if not isinstance(samples, Samples):
        raise TypeError(f"samples: expected the result of torchigd.trace, got {type(samples).__name__}")
    names = samples.config.outputs if outputs is None else _outputs(outputs)
    if names != samples.config.outputs:
        raise ValueError(f"outputs: shade evaluates the outputs traced ({list(samples.config.outputs)}), got {list(names)}")
    r = resolve(params, samples.meshes, samples.lights, samples.cameras, samples.background)
    c = samples.config
    config = Config(c.mesh_ids, c.light_kinds, c.width, c.height, c.spp, c.filter, c.outputs, c.threads, "interior",
                    0.0, str(r.dtype).split(".")[-1], samples.id, tuple(r.mesh_grad), c.sampler)
    img, ids, _ = _op.apply(config, samples.seed, False, r.inputs())
    out = _split(img, ids, config, r.batched, samples.views, r.device)
    return out if outputs is not None else out["rgb"]


def gradient_image(meshes, cam, params, wrt="translation", *, direction, **render_kwargs):
    """dI/dp along ``direction`` (forward mode): the image's change per unit step of ``params[wrt]``.

    Args:
        params: dict of tensors, as for render.
        wrt: the params key to differentiate (it must be in ``params``; default "translation").
        direction: required (keyword), a tangent of the same shape as ``params[wrt]`` (e.g. a unit vector
            for one axis; there is no default, so that no sum over components happens by accident).
        render_kwargs: as for render (lights, spp, seed, filter, background, threads, terms,
            edge_spp, outputs, sampler).

    Returns:
        a tensor shaped like render's image (a dict with ``outputs``), holding the derivative.
    """
    if not isinstance(params, dict) or wrt not in params:
        raise ValueError(f"wrt: {wrt!r} must be a key of params (got keys {list(params or {})})")
    primal = params[wrt]
    if not isinstance(primal, torch.Tensor):
        primal = torch.as_tensor(_checks.float_array(primal, f"params[{wrt!r}]"))
    if not isinstance(direction, torch.Tensor):
        direction = torch.as_tensor(_checks.float_array(direction, "direction"))
    if tuple(direction.shape) != tuple(primal.shape):
        raise ValueError(f"direction: expected shape {tuple(primal.shape)} like params[{wrt!r}], "
                         f"got {tuple(direction.shape)}")

    def f(x):
        return render(meshes, cam, {**params, wrt: x}, **render_kwargs)

    return torch.func.jvp(f, (primal.detach(),), (direction.to(primal.dtype),))[1]
