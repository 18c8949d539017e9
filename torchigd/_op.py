"""The render as torch operators.

Three ``torch.library.custom_op`` kernels (opaque to ``torch.compile``, with
fake shapes for tracing and vmap rules for ``torch.func``) wrap the C++
extension: ``torchigd::forward`` (the image), ``torchigd::backward`` (its
vector-Jacobian product) and ``torchigd::jvp`` (Jacobian-vector products; a
batch of tangents, as ``torch.func.jacfwd`` makes, runs as one K-tangent
pass). ``Estimator``, a ``torch.autograd.Function`` with ``setup_context``,
``jvp`` and ``vmap``, ties them together for autograd and ``torch.func``.

Everything crossing the kernels is a tensor or a plain number: meshes and
traced samples are referenced by integer ids into registries. The forward
keeps its hits for the backward in a registry entry named by a token tensor;
the backward frees it, and all kept hits together never exceed
``SAMPLE_CACHE_MB`` (older entries are dropped and re-traced, bit-identically).
"""
from __future__ import annotations

import functools
import inspect
import itertools
import threading
import weakref
from collections import OrderedDict
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from . import _checks
from .params import _forward_ad_active, _transform_active
from .params import _is_transformed as _wrapped  # a tensor wrapped by torch.func
from .rotations import _rodrigues_vjp

F64 = torch.float64
FILTERS = {"box": 0, "tent": 1, "gaussian": 2}
SAMPLERS = {"lattice": 0, "mirrored": 1}  # csrc/sampler.h: PixelPattern
OUTPUTS = ("rgb", "mask", "depth", "normal", "uv", "mesh_id", "face_id")
# channels per float output, in the order the kernels lay them out
CHANNELS = {"rgb": 3, "mask": 1, "depth": 1, "normal": 3, "uv": 2}

# Numerical guards (README, "Limits and guarantees"); module constants so that
# tests can measure their bias.
GRAZING_COS = 1e-3      # |cos| of the view angle below which the area Jacobian is clamped
LIGHT_RMIN_REL = 1e-4   # light distance clamp, relative to the size of the mesh hit
RAY_EPS_REL = 1e-6      # shadow-ray offset, relative to the size of the mesh hit (plus float32 rounding)
# The share of the primary boundary samples a silhouette edge keeps where no camera sample
# saw a surface behind it (csrc/depth_guide.h); 1 turns that guide off (benchmarks compare both).
PRIMARY_GUIDE_FLOOR = 0.25
# The share of its samples a contour edge keeps where tries at its midpoint and near both ends
# found nothing that counts: no visible receiver of its shadow, no surface behind its silhouette
# (csrc/boundary_terms.cpp); 1 turns the tries off (tests compare both).
EDGE_END_FLOOR = 0.05
# Hits kept by forwards for their backward or jvp, all renders together; beyond
# it the oldest are dropped (their backward re-traces). Memory stays bounded at any spp.
SAMPLE_CACHE_MB = 128

# the resolved tensors, in the kernels' order, and the params keys they come from (for messages)
TENSORS = ("R", "t", "albedo", "light_vec", "light_I", "cam_R", "cam_t", "intr", "background")
SOURCE = {"R": "params['rotation']", "t": "params['translation']", "albedo": "params['albedo']",
          "light_vec": "params['light_position'] / ['light_direction'] (or the lights)",
          "light_I": "params['light_intensity'] (or the lights)", "cam_R": "params['camera_rotation']",
          "cam_t": "params['camera_translation'] (or the camera)",
          "intr": "params['camera_focal'] / ['camera_principal'] (or the camera)", "background": "background"}
_BOUNDS = {"t": _checks.MAX_COORD, "light_vec": _checks.MAX_COORD, "cam_t": _checks.MAX_COORD,
           "intr": 1e12, "albedo": _checks.MAX_RADIOMETRIC, "light_I": _checks.MAX_RADIOMETRIC,
           "background": _checks.MAX_RADIOMETRIC}
_NON_NEGATIVE = ("albedo", "light_I")


class Config(NamedTuple):
    """What a call renders, apart from the tensors: plain values only (they
    become constants of a compiled graph)."""

    mesh_ids: tuple       # Mesh uids (scene.mesh_by_uid)
    light_kinds: tuple    # 0 point, 1 directional, 2 ambient
    width: int
    height: int
    spp: int
    filter: int
    outputs: tuple        # names from OUTPUTS
    threads: int
    terms: str
    edge_spp: float
    out_dtype: str        # "float16" / "bfloat16" / "float32" / "float64"
    records: int = 0      # shade(): the id of the traced samples (0: render)
    mesh_grad: tuple = ()  # per mesh: whether its parameters may be differentiated (empty: all)
    sampler: int = 0      # SAMPLERS: where a pixel's samples lie

    @property
    def channels(self) -> int:
        return sum(CHANNELS[o] for o in self.outputs if o in CHANNELS)

    def flags(self) -> list:
        return [o in self.outputs for o in ("rgb", "mask", "depth", "normal", "uv")] + [
            "mesh_id" in self.outputs or "face_id" in self.outputs]


def _encode(c: Config) -> tuple:
    """A Config as the kernels' arguments (custom ops take ints, floats, bools and strings)."""
    ints = [c.width, c.height, c.spp, c.filter, c.threads, c.records] + [int(f) for f in c.flags()] + [c.sampler]
    return list(c.mesh_ids), list(c.light_kinds), ints, [float(c.edge_spp)], f"{c.terms}|{c.out_dtype}", \
        [bool(x) for x in c.mesh_grad]


def _decode(mesh_ids, light_kinds, ints, floats, strings, mesh_grad) -> Config:
    width, height, spp, filt, threads, records = ints[:6]
    flags = ints[6:12]
    outputs = tuple(o for o, on in zip(("rgb", "mask", "depth", "normal", "uv"), flags[:5]) if on)
    if flags[5]:
        outputs += ("mesh_id", "face_id")
    terms, out_dtype = strings.split("|")
    return Config(tuple(mesh_ids), tuple(light_kinds), width, height, spp, filt, outputs, threads, terms, floats[0],
                  out_dtype, records, tuple(mesh_grad), ints[12])


# ---- registries --------------------------------------------------------------------------------

_lock = threading.Lock()
_tokens = itertools.count(1)
_caches: "OrderedDict[int, tuple]" = OrderedDict()  # token -> (SampleCache, its bytes), oldest first
_cached = [0]  # their bytes, all together
_records: "weakref.WeakValueDictionary[int, object]" = weakref.WeakValueDictionary()
_record_ids = itertools.count(1)


def register_records(samples) -> int:
    """An id for traced samples (torchigd.Samples), for shade()."""
    with _lock:
        rid = next(_record_ids)
        _records[rid] = samples
        return rid


# At most this many forwards keep hits at a time (the oldest are dropped first), whatever their size.
MAX_PENDING = 64


def _keep(cache) -> int:
    """Registers a forward's kept hits; drops the oldest beyond SAMPLE_CACHE_MB in total."""
    with _lock:
        token = next(_tokens)
        size = cache.bytes
        _caches[token] = (cache, size)
        _cached[0] += size
        budget = SAMPLE_CACHE_MB * 2**20
        while (_cached[0] > budget or len(_caches) > MAX_PENDING) and len(_caches) > 1:
            _, (_, old) = _caches.popitem(last=False)
            _cached[0] -= old
        return token


def _cache(token: int):
    with _lock:
        entry = _caches.get(int(token))
        return entry[0] if entry else None


def _release(token: int) -> None:
    with _lock:
        entry = _caches.pop(int(token), None)
        if entry:
            _cached[0] -= entry[1]


def cached_bytes() -> int:
    """Bytes of hits kept by forwards awaiting their backward (all renders)."""
    with _lock:
        return _cached[0]


@functools.lru_cache(maxsize=None)
def _tracer():
    """The extension module (imported on first use: importing torchigd does not load it)."""
    from . import _tracer as t

    return t


def _f64(x: Tensor) -> Tensor:
    """x detached as a CPU float64 C-contiguous tensor (resolve's already are: then no copy and no op)."""
    x = x.detach()
    if x.dtype is not F64 or x.device.type != "cpu" or not x.is_contiguous():
        x = x.to(device="cpu", dtype=F64).contiguous()
    return x


# ---- the kernels' work, on concrete tensors ---------------------------------------------------------

@functools.lru_cache(maxsize=256)
def _key_bounds(k: str, shape: tuple):
    """The lowest and highest each value of TENSORS array k (of this shape) may be, flat (_BOUNDS,
    _NON_NEGATIVE, focal lengths > 0; finite elsewhere)."""
    n = int(np.prod(shape))
    limit = _BOUNDS.get(k, np.finfo(np.float64).max)  # the largest finite value: inf fails
    low = np.full(shape, 0.0 if k in _NON_NEGATIVE else -limit)
    if k == "intr":
        low[..., :2] = np.nextafter(0.0, 1.0)  # focal lengths: positive
    return low.reshape(n), np.full(n, limit)


@functools.lru_cache(maxsize=64)
def _check_bounds(keys: tuple, shapes: tuple):
    """_key_bounds of these TENSORS keys (of these shapes) laid end to end: _Call._check in one pass;
    also as (lowest, highest) pairs of Python floats when they are few (see _Call._check)."""
    parts = [_key_bounds(k, shape) for k, shape in zip(keys, shapes)]
    lo, hi = np.concatenate([lo for lo, _ in parts]), np.concatenate([hi for _, hi in parts])
    return lo, hi, (list(zip(lo.tolist(), hi.tolist())) if lo.size <= _FEW_VALUES else None)


# At most this many values (a pose's R and t are 12) are checked as Python floats (_Call._check, the
# gradients' _overflowing): numpy's calls on a few values cost more, and the more right after a render
# has evicted the interpreter's caches.
_FEW_VALUES = 64


def _sources(tensors) -> tuple:
    """Per input, (the tensor, its version) where it is a scene constant of torchigd's own (whose
    conversion and checks a later call on the same tensor may reuse: _Call.with_inputs), else (None, 0)."""
    return tuple((x, x._version) if getattr(x, "_torchigd_constant", False) else (None, 0) for x in tensors)


class _Call:
    """One kernel call: the meshes, settings and arrays the C++ code takes."""

    def __init__(self, config: Config, seed: int, tensors, textures, vcolors, needs=None, moving=None,
                 check=True):
        from .scene import mesh_by_uid

        # the kernels only ever see plain tensors at first order; a tensor still wrapped by
        # torch.func here means a transform over a derivative (jacrev of jacrev, hessian)
        # (no transform active: no tensor can be wrapped, Function.apply unwraps dead wrappers)
        if _transform_active() and any(_wrapped(x) for x in list(tensors) + list(textures) + list(vcolors)):
            _no_second_order()
        self.config = config
        self.seed = seed
        self.meshes = [mesh_by_uid(u) for u in config.mesh_ids]
        self.values = {k: _f64(v) for k, v in zip(TENSORS, tensors)}
        self.textures = [None if x.numel() == 0 else _f64(x) for x in textures]
        self.vcolors = [None if x.numel() == 0 else _f64(x) for x in vcolors]
        self.needs = needs  # per input (TENSORS, textures, vcolors): whether its gradient is wanted
        self.moving = moving  # resolved keys differentiated (the boundary terms' decision)
        self._arrays = {k: v.numpy() for k, v in self.values.items()}
        if check:  # the backward and jvp take the forward's saved tensors, checked when it ran
            self._check()

    def _check(self, keys=TENSORS):
        """Values are checked here, once, where they are concrete (also under torch.compile and vmap):
        the arrays of `keys` in one pass, and one by one (for the message) only when something is wrong."""
        arrays = [self._arrays[k] for k in keys]
        lo, hi, pairs = _check_bounds(tuple(keys), tuple(a.shape for a in arrays))
        if pairs is not None:
            values = [v for a in arrays for v in a.ravel().tolist()]
            ok = all(low <= v <= high for v, (low, high) in zip(values, pairs))  # NaN fails
        else:
            flat = np.concatenate([a.reshape(-1) for a in arrays])
            ok = (flat >= lo).all() and (flat <= hi).all()  # NaN fails both
        if not ok:
            self._check_each()
        for name, arrays in (("params['texture']", self.textures), ("params['vertex_colors']", self.vcolors)):
            for m, a in enumerate(arrays):
                if a is not None and not bool(torch.isfinite(a).all()):
                    raise ValueError(f"{name}: mesh {m}'s contains NaN or Inf")
                if a is not None and bool((a < 0).any()):
                    raise ValueError(f"{name}: mesh {m}'s colours must be non-negative")

    def _check_each(self):
        for k, v in self._arrays.items():
            if not np.isfinite(v).all():
                raise ValueError(f"{SOURCE[k]}: contains NaN or Inf")
            if k in _BOUNDS:
                _checks.bounded(v, SOURCE[k], _BOUNDS[k])
            if k in _NON_NEGATIVE and (v < 0).any():
                raise ValueError(f"{SOURCE[k]}: must be non-negative")
        if (self._arrays["intr"][..., :2] <= 0).any():
            raise ValueError("params['camera_focal']: focal lengths must be positive")
        raise AssertionError("_check: the one-pass bounds and the checks one by one disagree")  # pragma: no cover

    @property
    def batch(self) -> int:
        return self.values["R"].shape[0]

    def _replaced(self, **fields) -> "_Call":
        """A copy of this call with some fields replaced (nothing converted or checked again)."""
        one = object.__new__(_Call)
        one.__dict__.update(self.__dict__, **fields)
        return one

    def with_inputs(self, sources: tuple, config: Config, seed: int, tensors) -> "_Call":
        """This kept call (_eager_call: made without params' textures or vertex colours) for the same
        config with other TENSORS inputs and none of those either: the inputs that are its `sources`
        (_sources of its inputs), unmodified since (the scene's constants, in a render loop), keep
        their conversion and checks; the others are converted and checked."""
        from .scene import mesh_by_uid

        values, arrays, fresh = dict(self.values), dict(self._arrays), []
        for k, x, (source, version) in zip(TENSORS, tensors, sources):
            if x is not source or x._version != version:
                values[k] = _f64(x)
                arrays[k] = values[k].numpy()
                fresh.append(k)
        call = self._replaced(config=config, seed=seed, meshes=[mesh_by_uid(u) for u in config.mesh_ids],
                              values=values, _arrays=arrays, needs=None, moving=None, _looks={})
        if fresh:
            call._check(tuple(fresh))
        return call

    def with_needs(self, needs) -> "_Call":
        """The same call for a backward that wants the gradients of `needs` (the forward's, reused)."""
        return self._replaced(needs=needs)

    def element(self, b: int) -> "_Call":
        """The same call for batch element b alone (shade() evaluates one pose at a time)."""
        values = {k: v[b:b + 1] for k, v in self.values.items()}
        return self._replaced(values=values, _arrays={k: v.numpy() for k, v in values.items()})

    def arrays(self) -> dict:
        return self._arrays

    def looks(self, grads=False) -> list:
        """The C++ Look of each mesh, with the texture and vertex-colour gradients that `grads` and
        self.needs want (made once per call and such choice: a kept call renders again, and a backward
        that wants none of them reuses the forward's)."""
        n, M = len(TENSORS), len(self.meshes)
        wanted = tuple(self.needs[n:n + 2 * M]) if grads and self.needs is not None else ()
        key = wanted if any(wanted) else ()
        kept = self.__dict__.setdefault("_looks", {})
        if key not in kept:
            kept[key] = self._make_looks(key)
        return kept[key]

    def _make_looks(self, wanted) -> list:
        """`wanted`: per mesh whether its texture's gradient is wanted, then whether its vertex
        colours' (empty: neither)."""
        T = _tracer()
        M = len(self.meshes)
        out = []
        for m, mesh in enumerate(self.meshes):
            tex = self.textures[m] if self.textures[m] is not None else mesh._kernel_texture()
            vc = self.vcolors[m] if self.vcolors[m] is not None else mesh.vertex_colors
            if isinstance(tex, Tensor):
                tex = tex.numpy()
            if isinstance(vc, Tensor):
                vc = vc.numpy()
            need_t, need_v = (bool(wanted[m]), bool(wanted[M + m])) if wanted else (False, False)
            arrays = (mesh.corner_uv, mesh.corner_normals, mesh.face_colors, vc,
                      tex if mesh.corner_uv is not None else None)
            kept = mesh.__dict__.get("_look_kept")  # the last Look of this mesh's own arrays
            if kept is not None and kept[1] == (mesh.texture_filter, need_t, need_v) and \
                    all(a is b for a, b in zip(kept[0], arrays)):
                out.append(kept[2])
                continue
            look = T.Look(corner_uv=arrays[0], corner_normal=arrays[1], face_color=arrays[2], vertex_color=arrays[3],
                          texture=arrays[4], nearest=mesh.texture_filter == "nearest", grad_texture=need_t,
                          grad_vertex_color=need_v)
            if self.textures[m] is None and self.vcolors[m] is None:  # the mesh's own: kept on it, for its life
                mesh.__dict__["_look_kept"] = (arrays, (mesh.texture_filter, need_t, need_v), look)
            out.append(look)
        return out

    def settings(self, boundary: bool):
        """The C++ Settings of this call; `boundary`: with the boundary terms' choice (the backward's).
        They depend only on the config, seed, scene_grad and that choice: made once and kept."""
        c = self.config
        scene_grad = self.needs is None or any(self.needs[i] for i, k in enumerate(TENSORS)
                                               if k in ("light_vec", "light_I", "cam_R", "cam_t", "intr", "background"))
        choice = None
        if boundary and c.terms != "interior":  # terms="interior" chooses no boundary term: the same Settings
            choice = _boundary_choice(self)
        return _kept_settings(c, self.seed, scene_grad, choice)

    def bvhs(self):
        return [m.bvh for m in self.meshes]

    def records(self):
        samples = _records.get(self.config.records)
        if samples is None:
            raise ValueError("samples: the traced samples no longer exist")
        return samples.records


# A lone mesh's boundary-term choice, per config and differentiated inputs: terms.choose reads no
# position, light or camera vector for one mesh (it can hide or cross no other), only what moves,
# the light kinds, the outputs and whether the mesh is convex or planar (fixed with its uid, which
# the config names). A pose fit's every backward asked again (~70 us, 2-3x that between renders).
_lone_choices: dict = {}


def _boundary_choice(call: _Call) -> tuple:
    """_choice_key(terms.choose_for_call(call)), kept for a lone mesh."""
    from .terms import choose_for_call

    if len(call.meshes) != 1:
        return _choice_key(choose_for_call(call))
    key = (call.config, tuple(call.needs or ()))
    got = _lone_choices.get(key)
    if got is None:
        if len(_lone_choices) >= 256:  # bounded like _kept_settings: a long session's configs come and go
            _lone_choices.clear()
        got = _lone_choices[key] = _choice_key(choose_for_call(call))
    return got


def _choice_key(choice) -> tuple:
    """What of a TermChoice the C++ Settings take, hashable (its reasons are for explain only)."""
    masks = tuple(None if m is None else tuple(m) for m in (choice.primary_meshes, choice.shadow_meshes))
    return (choice.primary, choice.shadow) + masks + (tuple(choice.intersections),)


@functools.lru_cache(maxsize=32)
def _kept_settings(c: Config, seed: int, scene_grad: bool, choice):
    """The Settings of a call, kept: a render loop asks for the same ones (meshes are immutable and
    their uids never reused, so the config names them). `choice`: a _choice_key, or None for no
    boundary term."""
    from .scene import mesh_by_uid

    primary, shadow, primary_meshes, shadow_meshes, crossing = choice or (False, False, None, None, ())
    meshes = [mesh_by_uid(u) for u in c.mesh_ids]
    return _tracer().Settings(
        width=c.width, height=c.height, filter=c.filter, spp=c.spp, seed=seed & (2**64 - 1),
        channels=c.flags(), light_kinds=list(c.light_kinds), pivots=np.stack([m.pivot for m in meshes]),
        mesh_size=[m.size for m in meshes], light_rmin_rel=LIGHT_RMIN_REL, ray_eps_rel=RAY_EPS_REL,
        grazing_cos=GRAZING_COS, threads=c.threads,
        mesh_grad=[1 if g else 0 for g in c.mesh_grad], scene_grad=scene_grad, primary_edges=bool(primary),
        shadow_edges=bool(shadow), edge_spp=float(c.edge_spp), primary_meshes=_mask(primary_meshes),
        shadow_meshes=_mask(shadow_meshes), intersection_pairs=[i for pair in crossing for i in pair],
        sampler=c.sampler, primary_guide_floor=PRIMARY_GUIDE_FLOOR,
        edge_end_floor=EDGE_END_FLOOR)


def _mask(flags):
    """Per-mesh flags for the C++ Settings; an empty list means every mesh."""
    return [] if flags is None else [1 if f else 0 for f in flags]


_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32, "float64": torch.float64}


def out_dtype(config: Config) -> torch.dtype:
    return _DTYPES[config.out_dtype]


def _image_shape(config: Config, B: int, V: int) -> tuple:
    return (B, V, config.height, config.width, config.channels)


def _forward_impl(call: _Call, keep: bool):
    c = call.config
    dtype = out_dtype(c)
    float32 = dtype != F64
    no_ids = torch.empty(0, dtype=torch.int32)  # made before the render, while the interpreter's caches are warm
    if c.records:
        looks = call.looks()
        img = torch.stack([torch.from_numpy(_tracer().shade_image(call.records(), call.settings(False),
                                                                  call.element(b).arrays(), looks))
                           for b in range(call.batch)])
        ids, cache, finite = None, None, None
    else:
        budget = int(SAMPLE_CACHE_MB * 2**20) if keep else 0  # the kernel keeps no more than its hits fill
        img, ids, cache, finite, background_only = _tracer().render_image(call.bvhs(), call.settings(False),
                                                                          call.arrays(), call.looks(), budget, float32)
        img = torch.from_numpy(img)
    out = img.to(dtype)
    _summary.of = None
    if out.dtype != img.dtype or finite is None:  # rounded to float16 / bfloat16 (or shaded): checked here
        # numpy, not torch, where it can on image-sized arrays: torch's OpenMP workers spin after each
        # parallel op and take the cores from the next render's threads (a third of a 64^2 render's time)
        finite = np.isfinite(img.numpy()).all() if out.dtype == img.dtype else bool(torch.isfinite(out).all())
    else:  # the kernel's own summary of the image it returned (bindings.cpp: summarize)
        _summary.of = (out.data_ptr(), background_only)
    if not finite:
        top = float(img.abs().max())
        raise ValueError(f"params: the image (largest value {top:.3g}) does not fit in {dtype}; use float64 "
                         "params or dimmer lights")
    token = _keep(cache) if cache is not None else 0
    ids = torch.from_numpy(ids) if ids is not None else no_ids
    return out, ids, torch.scalar_tensor(token, dtype=torch.int64)


# The last kernel image's "every pixel is the background" (rendering._warn_if_nothing_visible), with the
# address of the image it describes, per thread (None after an image the kernel did not summarize).
_summary = threading.local()


def background_only(img: Tensor):
    """Whether every pixel of `img` equals the background, as the kernel found when it made that image
    (None when it did not: another image, or one rounded to float16 / bfloat16 since)."""
    of = getattr(_summary, "of", None)
    return of[1] if of is not None and of[0] == img.data_ptr() else None


# (The last eager call, the _sources of its inputs) per config, for calls without params' textures or
# vertex colours, kept without its meshes and Looks (what is kept must not outlive them, nor hold a
# learned texture): a render loop passes the scene's constants (the same tensors) beside new poses,
# whose conversion alone is new.
_calls_kept: dict = {}


def _eager_call(config: Config, seed: int, inputs) -> _Call:
    """The kernel call on the flat inputs (TENSORS, then textures and vertex colours per mesh)."""
    n, M = len(TENSORS), len(config.mesh_ids)
    if any(x.numel() for x in inputs[n:]):  # params' textures or vertex colours: converted every call
        return _Call(config, seed, inputs[:n], inputs[n:n + M], inputs[n + M:])
    kept = _calls_kept.get(config)
    if kept is not None:
        call = kept[0].with_inputs(kept[1], config, seed, inputs[:n])
    else:
        call = _Call(config, seed, inputs[:n], inputs[n:n + M], inputs[n + M:])
        if len(_calls_kept) >= 16:  # bounded: a long session's configs come and go
            _calls_kept.clear()
    _calls_kept[config] = (call._replaced(meshes=None, _looks={}), _sources(inputs[:n]))
    return call


def _eager_forward(config: Config, seed: int, keep: bool, inputs, kept=None):
    """The forward on concrete tensors; `kept`: a dict that outlives the call (params.Resolved.kept of
    constant inputs, which are the same tensors every call): their conversion and checks are made once."""
    if kept is None:
        return _forward_impl(_eager_call(config, seed, inputs), keep)
    from .scene import mesh_by_uid

    made = kept.get("call")
    if made is None:
        call = _eager_call(config, seed, inputs)
        # no meshes, nor Looks of their arrays: what is kept must not outlive the user's meshes
        kept["call"] = call._replaced(meshes=None, _looks={})
    else:
        call = made._replaced(config=config, seed=seed, meshes=[mesh_by_uid(u) for u in config.mesh_ids], _looks={})
    return _forward_impl(call, keep)


# Estimator.forward hands its _Call to setup_context (which autograd runs right after it, on the
# same thread), so that the backward reuses its checked arrays instead of converting them again.
_handed = threading.local()


def _as_f64_numpy(t: Tensor) -> np.ndarray:
    """A C-contiguous float64 copy or view, converted by numpy where it can (see _forward_impl)."""
    t = t.detach().cpu()
    if t.dtype in (torch.float32, F64):
        return np.ascontiguousarray(t.numpy(), dtype=np.float64)
    return np.ascontiguousarray(t.to(F64).numpy())


# The largest finite value of each image dtype (torch.finfo per call costs more than the check it serves).
_DTYPE_MAX = {d: torch.finfo(d).max for d in (torch.float16, torch.bfloat16, torch.float32, F64)}


def _overflowing(grads: dict, keys: list, limit: float):
    """The first of `keys` whose gradient has a NaN or a value beyond +-limit, else None. The arrays
    are a few values each in a pose fit, where a loop over Python floats costs less than numpy's calls."""
    if sum(grads[k].size for k in keys) > _FEW_VALUES:
        return next((k for k in keys if not np.abs(grads[k]).max() <= limit), None)  # NaN fails
    return next((k for k in keys if not all(abs(v) <= limit for v in grads[k].ravel().tolist())), None)


def _backward_impl(call: _Call, grad: Tensor, token: int, release: bool = True, wanted_only: bool = False):
    """The gradient of each input (TENSORS, textures, vertex colours); `wanted_only`: None for the inputs
    call.needs does not want (the eager backward, which returns None for them anyway), not a tensor."""
    g = _as_f64_numpy(grad)
    if not np.all(np.isfinite(g)):
        raise ValueError("grad_output: the gradient flowing into render contains NaN or Inf")
    looks = call.looks(grads=True)
    if call.config.records:
        parts = [_tracer().shade_gradient(call.records(), call.settings(False), call.element(b).arrays(), looks, g[b])
                 for b in range(call.batch)]
        grads = {k: np.concatenate([p[0][k] for p in parts]) for k in TENSORS}
        agrads = [tuple(None if parts[0][1][m][kind] is None else sum(p[1][m][kind] for p in parts)
                        for kind in range(2)) for m in range(len(call.meshes))]
    else:
        grads, agrads = _tracer().render_gradient(call.bvhs(), call.settings(True), call.arrays(), looks, g,
                                                  _cache(token))
        if release:
            _release(token)
    wanted = [k for i, k in enumerate(TENSORS) if (call.needs is None or call.needs[i]) and grads[k].size]
    k = _overflowing(grads, wanted, _DTYPE_MAX[out_dtype(call.config)])
    if k is not None:
        raise ValueError(f"{SOURCE[k]}: its gradient (largest |value| {float(np.abs(grads[k]).max()):.3g}) overflows "
                         f"{call.config.out_dtype}; use float64 params or a smaller loss scale")
    want = [True] * (len(TENSORS) + 2 * len(call.meshes)) if call.needs is None or not wanted_only else call.needs
    out = [torch.from_numpy(grads[k]) if w else None for k, w in zip(TENSORS, want)]
    for kind, arrays in enumerate((call.textures, call.vcolors)):
        for m, mesh in enumerate(call.meshes):
            a = agrads[m][kind]
            ref = arrays[m]
            if not want[len(out)]:
                out.append(None)
            elif a is None or ref is None:
                out.append(torch.zeros(0, dtype=F64) if ref is None else torch.zeros_like(ref))
            else:
                out.append(torch.from_numpy(a).reshape(ref.shape))
    return out


def _tangent_arrays(call: _Call, tangents, K: int) -> tuple:
    """The tangents (each with a leading K) as the C++ arrays, and the appearance tangents."""
    d = {k: np.ascontiguousarray(_f64(t).reshape((K,) + call.values[k].shape).numpy())
         for k, t in zip(TENSORS, tangents[:len(TENSORS)])}
    M = len(call.meshes)
    rest = tangents[len(TENSORS):]
    looks = None
    if any(t.numel() for t in rest):
        looks = []
        for k in range(K):
            per = []
            for m in range(M):
                tex, vc = rest[m], rest[M + m]
                per.append((tex.detach().to(F64).reshape((K, -1))[k].numpy() if tex.numel() else None,
                            vc.detach().to(F64).reshape((K, -1))[k].numpy() if vc.numel() else None))
            looks.append(per)
    return d, looks


def _jvp_impl(call: _Call, token: int, tangents, K: int):
    d, look_t = _tangent_arrays(call, tangents, K)
    if call.config.records:
        looks = call.looks()
        img = torch.stack([torch.from_numpy(_tracer().shade_tangent(
            call.records(), call.settings(False), call.element(b).arrays(), looks,
            {k: np.ascontiguousarray(v[:, b:b + 1]) for k, v in d.items()}, look_t)) for b in range(call.batch)], 1)
    else:
        img = torch.from_numpy(_tracer().render_tangent(call.bvhs(), call.settings(True), call.arrays(), call.looks(),
                                                        d, look_t, _cache(token)))
    return img.to(out_dtype(call.config))


# ---- custom ops ----------------------------------------------------------------------------------

@torch.library.custom_op("torchigd::forward", mutates_args=())
def _forward_op(tensors: list[Tensor], textures: list[Tensor], vcolors: list[Tensor], seed: int, keep: bool,
                mesh_ids: list[int], light_kinds: list[int], ints: list[int], floats: list[float], strings: str,
                mesh_grad: list[bool]) -> tuple[Tensor, Tensor, Tensor]:
    config = _decode(mesh_ids, light_kinds, ints, floats, strings, mesh_grad)
    return _forward_impl(_Call(config, seed, tensors, textures, vcolors), keep)


@_forward_op.register_fake
def _(tensors, textures, vcolors, seed, keep, mesh_ids, light_kinds, ints, floats, strings, mesh_grad):
    config = _decode(mesh_ids, light_kinds, ints, floats, strings, mesh_grad)
    B, V = tensors[0].shape[0], tensors[5].shape[1]
    img = tensors[0].new_empty(_image_shape(config, B, V), dtype=out_dtype(config))
    ids = tensors[0].new_empty((B, V, config.height, config.width, 2) if config.flags()[5] else (0,), dtype=torch.int32)
    return img, ids, tensors[0].new_empty((), dtype=torch.int64)


@torch.library.custom_op("torchigd::backward", mutates_args=())
def _backward_op(grad: Tensor, token: Tensor, tensors: list[Tensor], textures: list[Tensor], vcolors: list[Tensor],
                 seed: int, mesh_ids: list[int], light_kinds: list[int], ints: list[int], floats: list[float],
                 strings: str, mesh_grad: list[bool], needs: list[bool]) -> list[Tensor]:
    config = _decode(mesh_ids, light_kinds, ints, floats, strings, mesh_grad)
    call = _Call(config, seed, tensors, textures, vcolors, needs=needs, check=False)
    return _backward_impl(call, grad, int(token))


@_backward_op.register_fake
def _(grad, token, tensors, textures, vcolors, seed, mesh_ids, light_kinds, ints, floats, strings, mesh_grad, needs):
    return [torch.empty_like(t, dtype=F64) for t in list(tensors) + list(textures) + list(vcolors)]


def _fold(x, d, K):
    """x with its vmapped axis d (None: not vmapped, broadcast) folded into the batch axis 0: (K * B, ...)."""
    x = x.movedim(d, 0) if d is not None else x.expand((K,) + x.shape)
    return x.reshape((K * x.shape[1],) + x.shape[2:])


def _scene_vmapped(in_dims_tensors, in_dims_appearance) -> bool:
    if any(d is not None for group in in_dims_appearance for d in group):
        raise ValueError("vmap: textures and vertex colours cannot be vmapped (they are shared by the batch)")
    return any(d is not None for d in in_dims_tensors)


@torch.library.register_vmap("torchigd::backward")
def _(info, in_dims, grad, token, tensors, textures, vcolors, seed, mesh_ids, light_kinds, ints, floats, strings,
      mesh_grad, needs):
    """Many cotangents at once (torch.func.jacrev): the kept hits serve all of them. A vmapped
    scene (vmap of grad) was rendered as one folded batch: its backward is one folded call too."""
    config = _decode(mesh_ids, light_kinds, ints, floats, strings, mesh_grad)
    K = info.batch_size
    if _scene_vmapped(in_dims[2], in_dims[3:5]):
        folded = [_fold(t, d, K) for t, d in zip(tensors, in_dims[2])]
        call = _Call(config, seed, folded, textures, vcolors, needs=needs, check=False)
        out = _backward_impl(call, _fold(grad, in_dims[0], K), int(token))
        return [g.reshape((K, -1) + g.shape[1:]) if i < len(TENSORS) else g for i, g in enumerate(out)], \
            [0] * len(TENSORS) + [None] * (len(out) - len(TENSORS))
    call = _Call(config, seed, tensors, textures, vcolors, needs=needs, check=False)
    g = grad.movedim(in_dims[0], 0)
    parts = [_backward_impl(call, g[k], int(token), release=False) for k in range(g.shape[0])]
    _release(int(token))
    return [torch.stack([p[i] for p in parts]) for i in range(len(parts[0]))], [0] * len(parts[0])


@torch.library.custom_op("torchigd::jvp", mutates_args=())
def _jvp_op(token: Tensor, tensors: list[Tensor], textures: list[Tensor], vcolors: list[Tensor],
            tangents: list[Tensor], seed: int, mesh_ids: list[int], light_kinds: list[int], ints: list[int],
            floats: list[float], strings: str, mesh_grad: list[bool], moving: list[bool]) -> Tensor:
    config = _decode(mesh_ids, light_kinds, ints, floats, strings, mesh_grad)
    call = _Call(config, seed, tensors, textures, vcolors, needs=moving, check=False)
    return _jvp_impl(call, int(token), tangents, 1)[0]


@_jvp_op.register_fake
def _(token, tensors, textures, vcolors, tangents, seed, mesh_ids, light_kinds, ints, floats, strings, mesh_grad,
      moving):
    config = _decode(mesh_ids, light_kinds, ints, floats, strings, mesh_grad)
    return tensors[0].new_empty(_image_shape(config, tensors[0].shape[0], tensors[5].shape[1]), dtype=out_dtype(config))


@torch.library.register_vmap("torchigd::jvp")
def _(info, in_dims, token, tensors, textures, vcolors, tangents, seed, mesh_ids, light_kinds, ints, floats, strings,
      mesh_grad, moving):
    """K tangents at once (torch.func.jacfwd, torchigd.jacobian): one pass shares the trace and each
    sample's evaluation. A vmapped scene (vmap of jvp) was rendered as one folded batch: so is its jvp."""
    config = _decode(mesh_ids, light_kinds, ints, floats, strings, mesh_grad)
    K = info.batch_size
    if _scene_vmapped(in_dims[1], in_dims[2:4]):
        folded = [_fold(t, d, K) for t, d in zip(tensors, in_dims[1])]
        call = _Call(config, seed, folded, textures, vcolors, needs=moving, check=False)
        ts = [_fold(t, d, K) if i < len(TENSORS) else t for i, (t, d) in enumerate(zip(tangents, in_dims[4]))]
        img = _jvp_impl(call, int(token), ts, 1)[0]
        return img.reshape((K, -1) + img.shape[1:]), 0
    call = _Call(config, seed, tensors, textures, vcolors, needs=moving, check=False)
    ts = [(t.movedim(d, 0) if d is not None else t.expand((K,) + t.shape)) for t, d in zip(tangents, in_dims[4])]
    return _jvp_impl(call, int(token), ts, K), 0


# ---- autograd ----------------------------------------------------------------------------------

class _NoSecondOrder(torch.autograd.Function):
    """Identity on a first derivative; differentiating it again raises. The
    kernels' derivatives are not themselves differentiable, and treating them
    as constants would make Hessians silently wrong wherever part of the chain
    runs in torch (the rotation's Rodrigues map, say)."""

    @staticmethod
    def forward(g, *anchors):
        return g.clone()

    @staticmethod
    def setup_context(ctx, inputs, output):
        pass

    @staticmethod
    def backward(ctx, _):
        raise RuntimeError("torchigd.render: second-order derivatives (create_graph=True followed by another "
                           "backward, torch.func.hessian) are not supported; the first derivative is exact, use "
                           "it with torchigd.optim.LevenbergMarquardt (Gauss-Newton) instead of Newton steps")

    @staticmethod
    def jvp(ctx, *_):
        _NoSecondOrder.backward(ctx, None)

    @staticmethod
    def vmap(info, in_dims, g, *anchors):
        return _NoSecondOrder.apply(g, *anchors), in_dims[0]


def _forward_transforms() -> int:
    """How many torch.func forward-mode transforms (jvp, jacfwd) are active."""
    if torch.compiler.is_compiling():
        return 0
    try:
        stack = torch._C._functorch.get_interpreter_stack() or []
    except AttributeError:  # pragma: no cover
        return 0
    return sum(1 for i in stack if i.key() == torch._C._functorch.TransformType.Jvp)


def _legacy_batched(x) -> bool:
    """Whether x is a batched tensor of torch's legacy vmap (torch.autograd.grad's is_grads_batched)."""
    try:
        return bool(torch._C._functorch.is_legacy_batchedtensor(x))
    except AttributeError:  # pragma: no cover
        return False


def _no_second_order():
    _NoSecondOrder.backward(None, None)


def _guard(grads, anchors):
    if torch.compiler.is_compiling():  # a compiled backward is not differentiable again anyway (torch says so)
        return grads
    if not torch.is_grad_enabled():  # a backward without create_graph: nothing can differentiate these
        return grads
    anchors = [a for a in anchors if isinstance(a, Tensor) and a.numel()]
    return [None if g is None else _NoSecondOrder.apply(g, *anchors) for g in grads]


def _setup(ctx, config, seed, tensors, output, also=()):
    """Estimator's setup_context for the backward: what it saves (the token, the resolved inputs, then
    `also`) and takes from the forward."""
    ctx.config, ctx.seed = config, seed
    ctx.call, _handed.call = getattr(_handed, "call", None), None
    ctx.save_for_backward(output[2], *tensors, *also)
    ctx.mark_non_differentiable(output[1], output[2])


def _input_grads(ctx, token, tensors, grad_image, needs) -> list:
    """Estimator's backward before _guard: the gradient of each resolved input `needs` wants (else None)."""
    if _forward_transforms():  # forward over reverse (torch.func.hessian)
        _no_second_order()
    if not torch.compiler.is_compiling() and _legacy_batched(grad_image):
        raise RuntimeError("torchigd.render: torch.autograd.grad(..., is_grads_batched=True) is not supported (torch's "
                           "legacy vmap has no rule for the render's kernels); use torch.func.vmap over "
                           "torch.func.vjp, or torch.func.jacrev, which batch the cotangents in one pass")
    config = ctx.config
    n, M = len(TENSORS), len(config.mesh_ids)
    if torch.compiler.is_compiling() or any(_wrapped(x) for x in (grad_image, *tensors)):  # traced, or jacrev
        with torch.no_grad():
            grads = _backward_op(grad_image.contiguous(), token, tensors[:n], tensors[n:n + M], tensors[n + M:],
                                 ctx.seed, *_encode(config), needs)
    else:  # eager: the kernel itself, as in forward
        # the saved tensors are the forward's (their access above checked they were not modified since)
        call = ctx.call.with_needs(needs) if ctx.call is not None else \
            _Call(config, ctx.seed, tensors[:n], tensors[n:n + M], tensors[n + M:], needs=needs, check=False)
        grads = _backward_impl(call, grad_image, int(token), wanted_only=True)
    return [g.to(t.dtype) if need else None for g, t, need in zip(grads, tensors, needs)]


class Estimator(torch.autograd.Function):
    """The estimator R(t; t0) (METHOD.md section 3) as a differentiable
    function of the resolved scene tensors (TENSORS, then per-mesh textures
    and vertex colours: empty tensors where the mesh's own are used) ->
    ((B, V, H, W, C) image, ids, token). Without ``jvp``: torch.compile traces
    this class; eager code uses EstimatorJvp."""

    @staticmethod
    def forward(config, seed, keep, *inputs):
        _handed.call = None
        if not torch.compiler.is_compiling():  # eager: the kernel itself (the custom op is for tracing)
            call = _eager_call(config, seed, inputs)
            out = _forward_impl(call, keep)
            _handed.call = call
            return out
        n, M = len(TENSORS), len(config.mesh_ids)
        enc = _encode(config)
        with torch.no_grad():
            return _forward_op(list(inputs[:n]), list(inputs[n:n + M]), list(inputs[n + M:]), seed, keep, *enc)

    @staticmethod
    def setup_context(ctx, inputs, output):
        config, seed, keep, *tensors = inputs
        _setup(ctx, config, seed, tensors, output)
        ctx.save_for_forward(output[2], *tensors)

    @staticmethod
    def backward(ctx, grad_image, _ids, _token):
        token, *tensors = ctx.saved_tensors
        grads = _input_grads(ctx, token, tensors, grad_image, list(ctx.needs_input_grad[3:]))
        return (None, None, None, *_guard(grads, tensors))

    @staticmethod
    def vmap(info, in_dims, config, seed, keep, *inputs):
        """vmap over the render: the vmapped axis joins the batch axis (one call, common random numbers)."""
        n, M = len(TENSORS), len(config.mesh_ids)
        K = info.batch_size
        _scene_vmapped(in_dims[3:3 + n], [in_dims[3 + n:]])
        flat = [_fold(x, d, K) if i < n else x for i, (x, d) in enumerate(zip(inputs, in_dims[3:]))]
        fn = Estimator if torch.compiler.is_compiling() else EstimatorJvp
        img, ids, token = fn.apply(config, seed, keep, *flat)
        img = img.reshape((K, -1) + img.shape[1:])
        ids = ids.reshape((K, -1) + ids.shape[1:]) if ids.numel() else ids
        return (img, ids, token), (0, 0 if ids.numel() else None, None)


class EstimatorJvp(Estimator):
    """Estimator with forward mode (gradient_image, torch.func.jvp / jacfwd)."""

    @staticmethod
    def jvp(ctx, _config, _seed, _keep, *tangents):
        if _forward_transforms() > 1:  # forward over forward (jacfwd of jacfwd)
            _no_second_order()
        token, *tensors = ctx.saved_tensors
        config = ctx.config
        n, M = len(TENSORS), len(config.mesh_ids)
        ts = [torch.zeros_like(x, dtype=F64) if t is None else t for t, x in zip(tangents, tensors)]
        moving = [t is not None for t in tangents]
        with torch.no_grad():
            img = _jvp_op(token, tensors[:n], tensors[n:n + M], tensors[n + M:], ts, ctx.seed, *_encode(config),
                          moving)
        return _guard([img], tensors)[0], None, None


class _Direct:
    """What EstimatorDirect's node takes besides its inputs: the resolved tensors the kernels see, and per
    pose given directly (params.Resolved.direct) its user's shape and dtype, dR/dw (None: a translation)
    and the camera's own rotation its matrix multiplies (None: a mesh's rotation or a translation)."""

    __slots__ = ("resolved", "pullbacks")

    def __init__(self, resolved, taken):
        self.resolved = resolved
        self.pullbacks = {i: (tuple(user.shape), user.dtype, J, C) for i, (user, J, C) in taken.items()}


class EstimatorDirect(torch.autograd.Function):
    """Estimator whose mesh and camera translation and rotation inputs are the user's own tensors (eager
    reverse mode on plain CPU float tensors: params.resolve(direct=True)): their cast, reshape, Rodrigues
    map (and a camera's product with its own rotation, and sum with its own position) are made inside
    this one node instead of in three to eight more, each a step of every forward and backward in Python.
    The same arithmetic as that chain (rotations._Rodrigues, the product's backward), so the same gradients."""

    @staticmethod
    def forward(config, seed, keep, direct, *inputs):
        return Estimator.forward(config, seed, keep, *direct.resolved)

    @staticmethod
    def setup_context(ctx, inputs, output):
        config, seed, _keep, direct, *given = inputs
        # the user's poses are saved too: a gradient made with create_graph must depend on them (_guard)
        _setup(ctx, config, seed, direct.resolved, output, also=[given[i] for i in direct.pullbacks])
        ctx.pullbacks = direct.pullbacks  # reverse mode only: nothing saved for forward

    @staticmethod
    def backward(ctx, grad_image, _ids, _token):
        token, *saved = ctx.saved_tensors
        tensors, users = saved[:len(saved) - len(ctx.pullbacks)], saved[len(saved) - len(ctx.pullbacks):]
        grads = _input_grads(ctx, token, tensors, grad_image, list(ctx.needs_input_grad[4:]))
        anchors = list(tensors)
        for (i, (shape, dtype, J, C)), user in zip(ctx.pullbacks.items(), users):
            anchors[i] = user
            if grads[i] is not None:  # the backward of the chain of nodes this one replaces
                g = grads[i] if C is None else grads[i] @ C.transpose(-1, -2)  # of R(w) @ C
                g = g if J is None else _rodrigues_vjp(J, g)
                grads[i] = g.reshape(shape).to(dtype)
        return (None, None, None, None, *_guard(grads, anchors))


# torch.autograd.Function.apply binds the arguments of a setup_context-style Function with
# inspect.signature on every call; a signature computed once spares it the parsing (~10 us a call).
for _fn in (Estimator.forward, EstimatorDirect.forward, _NoSecondOrder.forward):
    _fn.__signature__ = inspect.signature(_fn)


def _eager_apply(cls, *args):
    """cls.apply(*args) for an eager node. torch.autograd.Function.apply binds its arguments to forward's
    signature (inspect) and walks them for dead torch.func wrappers before it calls the C++ apply (~55 us a
    call here, a tight loop); the nodes' arguments are all positional (forward has no defaults), so the
    C++ apply (which also runs jvp under forward-mode AD) is called itself where no torch.func transform
    runs and no tensor is wrapped (torch.func needs Function.apply's custom_function_call, and a tensor
    left by a finished transform its unwrapping)."""
    if _transform_active() or any(isinstance(x, Tensor) and _wrapped(x) for x in args):
        return cls.apply(*args)
    return super(torch.autograd.Function, cls).apply(*args)


def apply(config: Config, seed: int, keep: bool, inputs, kept=None, direct=None):
    """((B, V, H, W, C) image, ids, token) = the estimator at ``inputs``; `kept`: they are the scene's own
    constants, through which nothing can be differentiated (params.Resolved.constant), and this their dict;
    `direct`: params.Resolved.direct (the node takes those poses as the user gave them: EstimatorDirect)."""
    if direct:
        given = list(inputs)
        for i, (user, _, _) in direct.items():
            given[i] = user
        return _eager_apply(EstimatorDirect, config, seed, keep, _Direct(inputs, direct), *given)
    if kept is not None and not torch.compiler.is_compiling():
        return _eager_forward(config, seed, keep, inputs, kept)
    if (not keep and not torch.compiler.is_compiling() and not _forward_ad_active()
                    and not any(x.requires_grad or _wrapped(x) for x in inputs)):  # nothing can be differentiated: no node
        return _eager_forward(config, seed, keep, inputs)
    if torch.compiler.is_compiling():
        if not any(x.requires_grad for x in inputs):  # nothing to differentiate: the kernel alone
            n, M = len(TENSORS), len(config.mesh_ids)
            return _forward_op(list(inputs[:n]), list(inputs[n:n + M]), list(inputs[n + M:]), seed, keep,
                               *_encode(config))
        return Estimator.apply(config, seed, keep, *inputs)
    return _eager_apply(EstimatorJvp, config, seed, keep, *inputs)
