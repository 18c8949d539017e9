"""The ``params`` dict: validation and resolution into the world transforms,
albedos, lights, cameras and appearance arrays that the kernels differentiate.

Every key is optional and differentiable (M meshes, V cameras, L lights of
which P point and D directional, in the order of the lights list):

====================  ==================================  ==================================================
key                   shape                               meaning
====================  ==================================  ==================================================
translation           (M, 3); (3,) for one mesh           ``x' = R (x - pivot) + pivot + t``
rotation              (M, 3); (3,) for one mesh           axis-angle (radians) about each mesh's pivot
albedo                (M, 3); (3,) for one mesh           replaces each mesh's albedo (scales its texture/colours)
camera_translation    (3,) all views, or (V, 3)           added to each camera's centre (world frame)
camera_rotation       (3,) all views, or (V, 3)           axis-angle w: camera-to-world rotation becomes
                                                          exp(w) R (a turn in the world frame about the centre)
camera_focal          (2,) all views, or (V, 2)           replaces (fx, fy), pixels
camera_principal      (2,) all views, or (V, 2)           replaces (cx, cy), pixels (corner convention)
light_intensity       (L, 3) or (L,); (3,) or () for one  replaces each light's intensity
light_position        (P, 3); (3,) for one                replaces the point lights' positions
light_direction       (D, 3); (3,) for one                replaces the directional lights' directions
texture               (Ht, Wt, 3), or a list per mesh      replaces a textured mesh's texture (linear RGB)
vertex_colors         (V_m, 3), or a list per mesh          replaces (or gives) a mesh's vertex colours
====================  ==================================  ==================================================

Mesh keys also take a list with one entry per mesh, each (3,) or None (the
mesh's rest pose or own albedo): a mesh whose entries do not require grad
then costs no backward work, and so does a row of ``torch.stack([...])``
built from a tensor that does not.

Batches are explicit: a leading dimension B on the full per-item shape,
``(B, M, 3)``, ``(B, V, 3)``, ``(B, L, 3)`` ..., renders B images in one call
(every element with the same samples: common random numbers). With one
mesh, ``(B, 3)`` is refused rather than guessed (it could be a rotation
matrix, or per-face colours): write ``(B, 1, 3)``, or use ``torch.func.vmap``.
Textures and vertex colours are shared by the batch.

The image's dtype is torch's promotion of every floating params value and a
tensor background (``torch.result_type`` semantics; integer tensors count as
the default dtype); with no tensors, the default dtype. Kernels compute in
float64 whatever the dtype; a float16 / bfloat16 image or gradient that
would overflow raises.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.autograd.forward_ad as fwAD

from . import _checks
from .rotations import _rodrigues_kernel, rotation_matrices

MESH_KEYS = ("translation", "rotation", "albedo")
ROTATION_KEYS = ("rotation", "camera_rotation")
CAMERA_KEYS = ("camera_translation", "camera_rotation", "camera_focal", "camera_principal")
LIGHT_KEYS = ("light_intensity", "light_position", "light_direction")
APPEARANCE_KEYS = ("texture", "vertex_colors")
KEYS = MESH_KEYS + CAMERA_KEYS + LIGHT_KEYS + APPEARANCE_KEYS

F64 = torch.float64


@dataclass
class Resolved:
    """Inputs of the kernels: float64 CPU tensors with a leading batch axis B,
    differentiable with respect to the user's params through ordinary torch ops."""

    tensors: list        # R (B,M,3,3), t, albedo (B,M,3), light_vec, light_I (B,L,3), cam_R (B,V,3,3), cam_t (B,V,3),
                         # intr (B,V,4), background (B,3)
    textures: list       # per mesh: (Ht, Wt, 3) tensor, or an empty tensor (the mesh's own)
    vertex_colors: list  # per mesh: (V_m, 3) tensor, or empty
    batched: bool        # the user's params had a batch axis
    dtype: torch.dtype   # of the returned image
    device: torch.device
    mesh_grad: tuple     # per mesh: whether any of its parameters may be differentiated
    constant: bool = False  # made of the scene's own constants alone: nothing can be differentiated
    kept: dict = None       # with `constant`: what the kernel calls made of these tensors keep (_op._eager_forward)
    # resolve(direct=True): index in tensors -> (the user's tensor, dR/dw of a rotation or None, the camera's
    # own rotation C that a camera rotation's matrix multiplies, R(w) @ C, or None) for the poses the
    # render's node takes as they are (their entries in tensors are then detached: _op.EstimatorDirect)
    direct: dict = None

    def inputs(self) -> list:
        return list(self.tensors) + list(self.textures) + list(self.vertex_colors)

    @property
    def batch(self) -> int:
        return self.tensors[0].shape[0]


def _is_transformed(x) -> bool:
    """Whether x is wrapped by torch.func (vmap, grad, jvp): its requires_grad says nothing then."""
    try:
        return bool(torch._C._functorch.is_functorch_wrapped_tensor(x))
    except AttributeError:  # pragma: no cover
        return False


def _transform_active() -> bool:
    """Whether a torch.func transform is running (torch.autograd.Function.apply asks the same; with none,
    it unwraps dead wrappers, and a tensor no transform wrapped can still have no storage under one)."""
    try:
        return torch._C._are_functorch_transforms_active()
    except AttributeError:  # pragma: no cover
        return False


def _forward_ad_active() -> bool:
    """Whether an eager forward-mode AD level (torch.autograd.forward_ad.dual_level) is open."""
    return getattr(fwAD, "_current_level", -1) >= 0


def _tracked(x) -> bool:
    """Whether a gradient (reverse or forward mode) may flow through x."""
    if torch.compiler.is_compiling() or _is_transformed(x):
        return True
    if x.requires_grad:
        return True
    return _forward_ad_active() and fwAD.unpack_dual(x).tangent is not None


def _rows_tracked(x, count: int) -> list:
    """Per row of a (count, ...) value, whether a gradient may flow into it: a
    ``torch.stack`` of tensors of which some are constant tells row by row."""
    if not _tracked(x):
        return [False] * count
    fn = None if torch.compiler.is_compiling() or _is_transformed(x) else x.grad_fn
    if fn is not None and fn.name() == "StackBackward0" and getattr(fn, "_saved_dim", None) == 0 \
            and len(fn.next_functions) == count:
        return [f is not None for f, _ in fn.next_functions]
    return [True] * count


def _tensor(value, name: str) -> torch.Tensor:
    """A floating tensor (numbers, arrays and integer tensors converted); shapes only, values are
    checked where the kernels read them (so that torch.compile and vmap see no data-dependent code)."""
    if not isinstance(value, torch.Tensor):
        value = torch.as_tensor(_checks.float_array(value, name))
    if value.device.type == "meta":
        raise ValueError(f"{name}: a meta tensor has no values")
    if value.dtype == torch.bool or value.is_complex():
        raise TypeError(f"{name}: expected a real floating tensor, got {value.dtype}")
    if not value.is_floating_point():
        value = value.to(torch.get_default_dtype())
    return value


def _hint(key: str, shape: tuple, count: int, width: int, mesh=None) -> str:
    if key in ("rotation", "camera_rotation") and shape[-2:] == (3, 3):
        return " (a rotation matrix? params take axis-angle vectors: torchigd.matrix_to_axis_angle(R))"
    if key == "albedo" and mesh is not None and len(shape) == 2 and shape[0] in (len(mesh.faces), len(mesh.vertices)):
        return " (per-face or per-vertex colours? use Mesh(face_colors=...) or params['vertex_colors'])"
    if count == 1 and len(shape) == 2 and shape[1] == width:
        return f" (a batch of {shape[0]}? batches are explicit: pass shape ({shape[0]}, 1, {width}), or torch.func.vmap)"
    return ""


def _items(key: str, value, count: int, width: int, what: str, shared: bool = False, greys: bool = False,
           mesh=None):
    """(B or None, the shape (b, c, w) to reshape one params value to, the (b, count, width) to expand
    that to) for one params value: b is B for a batch, else 1; c is 1 where one row is broadcast.

    Unbatched forms: (count, width); (width,) when count == 1 or ``shared``
    (then broadcast); with ``greys`` also (count,) and, when count == 1, ().
    Batched: (B, count, width) only."""
    shape = tuple(value.shape)
    full = (1, count, width)
    if shape == (count, width):
        return None, full, full
    if shape == (width,) and (count == 1 or shared):
        return None, (1, 1, width), full
    if greys and shape == (count,):
        return None, (1, count, 1), full
    if greys and count == 1 and shape == ():
        return None, (1, 1, 1), full
    if len(shape) == 3 and shape[1:] == (count, width):
        if shape[0] == 0:
            raise ValueError(f"params[{key!r}]: an empty batch")
        return shape[0], shape, shape
    forms = [(count, width)] + ([(width,)] if count == 1 or shared else []) + \
        ([(count,)] + ([()] if count == 1 else []) if greys else [])
    pretty = " or ".join(str(f) for f in forms) + f", or (B, {count}, {width}) for a batch of B"
    raise ValueError(f"params[{key!r}]: expected shape {pretty} for {count} {what}, got {shape}"
                     + _hint(key, shape, count, width, mesh))


def _in_layout(value, shape: tuple, full: tuple) -> torch.Tensor:
    """A params value as float64 (b, count, width): the cast first, then one view and at most one
    expand (each op is an autograd node and a backward step)."""
    x = value.to(device="cpu", dtype=F64)
    if tuple(x.shape) != shape:
        x = x.reshape(shape)
    return x if shape == full else x.expand(full)


def _per_mesh_list(key: str, value, meshes, default):
    """A list with one entry per mesh (None: the default) as an (M, 3) tensor, and which entries are tracked."""
    M = len(meshes)
    if len(value) != M:
        raise ValueError(f"params[{key!r}]: a list needs one entry per mesh ({M}), got {len(value)}")
    rows, tracked = [], []
    for m, entry in enumerate(value):
        if entry is None:
            rows.append(default(m))
            tracked.append(False)
            continue
        x = _tensor(entry, f"params[{key!r}][{m}]")
        if tuple(x.shape) != (3,):
            raise ValueError(f"params[{key!r}][{m}]: expected shape (3,), got {tuple(x.shape)}")
        rows.append(x)
        tracked.append(_tracked(x))
    return rows, tracked


def _checked(params) -> dict:
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise TypeError(f"params: expected a dict of tensors, got {type(params).__name__}")
    unknown = sorted(set(params) - set(KEYS))
    if unknown:
        raise ValueError(f"params: unknown key(s) {unknown}; known keys are {list(KEYS)}")
    return params


def _appearance(key: str, value, meshes, want: str):
    """params['texture'] / ['vertex_colors'] as one tensor (or None) per mesh."""
    M = len(meshes)
    if isinstance(value, (list, tuple)):
        if len(value) != M:
            raise ValueError(f"params[{key!r}]: a list needs one entry per mesh ({M}), got {len(value)}")
        entries = list(value)
    else:
        holders = [m for m, mesh in enumerate(meshes) if getattr(mesh, want) is not None]
        if len(holders) != 1 and not (M == 1 and key == "vertex_colors"):
            raise ValueError(f"params[{key!r}]: a single tensor needs exactly one mesh with {want.replace('_', ' ')} "
                             f"({len(holders)} have one); pass a list with one entry (or None) per mesh")
        entries = [None] * M
        entries[holders[0] if holders else 0] = value
    out = []
    for m, (mesh, entry) in enumerate(zip(meshes, entries)):
        if entry is None:
            out.append(None)
            continue
        x = _tensor(entry, f"params[{key!r}]")
        if key == "texture":
            if mesh.corner_uv is None:
                raise ValueError(f"params['texture']: mesh {m} has no uv coordinates to map a texture with")
            if x.dim() != 3 or x.shape[2] != 3 or x.shape[0] < 1 or x.shape[1] < 1:
                raise ValueError(f"params['texture']: expected an (Ht, Wt, 3) linear RGB tensor for mesh {m}, "
                                 f"got {tuple(x.shape)}")
        else:
            if mesh.texture is not None:
                raise ValueError(f"params['vertex_colors']: mesh {m} is textured (its texture colours it)")
            if tuple(x.shape) != (len(mesh.vertices), 3):
                raise ValueError(f"params['vertex_colors']: expected shape ({len(mesh.vertices)}, 3) for mesh {m}, "
                                 f"got {tuple(x.shape)}")
        out.append(x)
    return out


def _constant_rgb(value) -> torch.Tensor:
    """A scalar or 3 Python numbers (the background) as a tensor, in pure Python (traceable)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        values = [float(value)] * 3
    elif isinstance(value, (list, tuple)) and len(value) == 3 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        values = [float(x) for x in value]
    else:
        values = _checks.rgb(value, "background").tolist()  # numpy input: checked by the general path
    if any(x != x or x in (float("inf"), float("-inf")) for x in values):
        raise ValueError("background: contains NaN or Inf")
    if any(x < 0 for x in values):
        raise ValueError(f"background: must be non-negative, got {values}")
    if torch.compiler.is_compiling():
        return torch.tensor(values, dtype=F64)
    return _rgb_tensor(tuple(values))


@functools.lru_cache(maxsize=64)
def _rgb_tensor(values: tuple) -> torch.Tensor:
    """A constant background as a tensor, kept by value (read only, like _SceneConstants)."""
    return torch.tensor(values, dtype=F64)


def result_dtype(values) -> torch.dtype:
    """torch's promotion of the floating tensors among ``values`` (default dtype without any)."""
    dtype = None
    for v in values:
        if isinstance(v, torch.Tensor):
            d = v.dtype if v.is_floating_point() else torch.get_default_dtype()
            dtype = d if dtype is None else torch.promote_types(dtype, d)
    return torch.get_default_dtype() if dtype is None else dtype


@dataclass
class _SceneConstants:
    """What the kernels read of the scene's own objects when params leave it alone: the rest
    poses, albedos, lights and cameras, stacked (1, M, ...), (1, L, ...) and (1, V, ...)."""

    t: torch.Tensor
    R: torch.Tensor
    albedo: torch.Tensor
    light_vec: torch.Tensor
    light_I: torch.Tensor
    cam_R: torch.Tensor
    cam_t: torch.Tensor
    intr: torch.Tensor
    # resolve() without params, per (background, default dtype): constants only, so kept too
    unposed: dict = field(default_factory=dict, compare=False)


def _internal(x: torch.Tensor) -> torch.Tensor:
    """x, marked as a tensor of torchigd's own that nothing writes to (a scene constant, never handed
    to the user): a kernel call may reuse its conversion and checks from the call before
    (_op._Call.with_inputs). A user's tensor can change without a version bump (through .data)."""
    x._torchigd_constant = True
    return x


def _stack_constants(meshes, lights, cameras) -> _SceneConstants:
    M = len(meshes)

    def none():  # no lights: an empty tensor each (autograd.Function inputs must be distinct)
        return torch.zeros(1, 0, 3, dtype=F64)

    made = _SceneConstants(
        torch.zeros(1, M, 3, dtype=F64), torch.eye(3, dtype=F64).expand(1, M, 3, 3),
        torch.stack([m._albedo_t for m in meshes])[None],
        torch.stack([l._t[0] for l in lights])[None] if lights else none(),
        torch.stack([l._t[1] for l in lights])[None] if lights else none(),
        torch.stack([c._t[0] for c in cameras])[None], torch.stack([c._t[1] for c in cameras])[None],
        torch.stack([c._t[2] for c in cameras])[None])
    for f in ("t", "R", "albedo", "light_vec", "light_I", "cam_R", "cam_t", "intr"):
        _internal(getattr(made, f))
    return made


# The same scene in a render loop stacks the same constants: they are kept per scene (its objects
# are immutable; weak references make sure a key's objects are still the ones it was made of).
_constants_kept: dict = {}


def _scene_constants(meshes, lights, cameras) -> _SceneConstants:
    if torch.compiler.is_compiling():
        return _stack_constants(meshes, lights, cameras)
    objects = (*meshes, *lights, *cameras)
    key = (len(meshes), len(lights), tuple(id(o) for o in objects))
    kept = _constants_kept.get(key)
    if kept is not None and all(r() is o for r, o in zip(kept[0], objects)):
        return kept[1]
    import weakref

    made = _stack_constants(meshes, lights, cameras)
    if len(_constants_kept) >= 16:
        _constants_kept.clear()
    _constants_kept[key] = (tuple(weakref.ref(o) for o in objects), made)
    return made


@functools.lru_cache(maxsize=64)
def _specs(M: int, V: int, L: int, P: int, D: int) -> dict:
    """Per params key: (count, width, what, shared, greys) for M meshes, V cameras, L lights (P point, D directional)."""
    return {
        "translation": (M, 3, "mesh(es)", False, False), "rotation": (M, 3, "mesh(es)", False, False),
        "albedo": (M, 3, "mesh(es)", False, False),
        "camera_translation": (V, 3, "camera(s)", True, False), "camera_rotation": (V, 3, "camera(s)", True, False),
        "camera_focal": (V, 2, "camera(s)", True, False), "camera_principal": (V, 2, "camera(s)", True, False),
        "light_intensity": (L, 3, "light(s)", False, True),
        "light_position": (P, 3, "point light(s)", False, False),
        "light_direction": (D, 3, "directional light(s)", False, False),
    }


def resolve(params, meshes, lights, cameras, background=0.0, direct=False) -> Resolved:
    """The kernels' inputs for these params (see the module docstring for the shapes); `direct`: the
    caller's node may take the poses as the user gave them (Resolved.direct; render's does)."""
    if not params and isinstance(params, (dict, type(None))) and _is_number_rgb(background) \
            and not torch.compiler.is_compiling():
        return _unposed(meshes, lights, cameras, background)
    key = _signature(params, meshes, lights, cameras, background)
    layout = _layouts.get(key) if key is not None else None
    if layout is not None:  # checked before: its tensors alone
        return _assemble(layout, params, {}, [None] * len(meshes), [None] * len(meshes), meshes, lights, cameras,
                         direct)
    r, layout = _resolve(params, meshes, lights, cameras, background, direct)
    if key is not None:
        if len(_layouts) >= 64:
            _layouts.clear()
        _layouts[key] = layout
    return r


# _Layouts by _signature: a render loop passes params of the same keys, shapes and dtypes every step.
_layouts: dict = {}


def _signature(params, meshes, lights, cameras, background):
    """What a _Layout depends on, for params that are a dict of floating tensors only (no lists, textures
    or vertex colours) and a background of Python numbers; None for any other call (checked in full)."""
    if not isinstance(params, dict) or not _is_number_rgb(background) or torch.compiler.is_compiling():
        return None
    entries = []
    for k, v in params.items():
        if k not in KEYS or k in APPEARANCE_KEYS or not isinstance(v, torch.Tensor) or not v.is_floating_point():
            return None
        entries.append((k, tuple(v.shape), v.dtype, v.device))
    return (len(meshes), len(cameras), tuple(l.kind for l in lights), tuple(entries), background,
            torch.get_default_dtype())


def _is_number_rgb(value) -> bool:
    """A background given as Python numbers (a scalar or 3), which resolve() can key a cache on."""
    def number(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool)
    return number(value) or (isinstance(value, tuple) and len(value) == 3 and all(number(x) for x in value))


def _unposed(meshes, lights, cameras, background) -> Resolved:
    """resolve() without params: the scene's own constants, made once per scene and background (the
    same tensors every call, so that their conversion for the kernels is kept too: _op._eager_forward)."""
    _constant_rgb(background)  # its checks, every call
    kept = _scene_constants(meshes, lights, cameras).unposed
    key = (background, torch.get_default_dtype())
    r = kept.get(key)
    if r is None:
        r = kept[key] = dataclasses.replace(_resolve({}, meshes, lights, cameras, background)[0], constant=True,
                                            kept={})
    return r


def _resolve(params, meshes, lights, cameras, background, direct=False):
    """(Resolved, its _Layout): the checks of every argument, then the tensors."""
    raw = _checked(params)
    M, L, V = len(meshes), len(lights), len(cameras)
    point = [i for i, l in enumerate(lights) if l.kind == 0]
    directional = [i for i, l in enumerate(lights) if l.kind == 1]
    values, lists = {}, {}
    for k, v in raw.items():
        if k in APPEARANCE_KEYS:
            continue
        if k in MESH_KEYS and isinstance(v, (list, tuple)) and any(isinstance(x, torch.Tensor) or x is None for x in v):
            lists[k] = v
        else:
            values[k] = _tensor(v, f"params[{k!r}]")
    bg = _tensor(background, "background") if isinstance(background, torch.Tensor) else _constant_rgb(background)
    if bg.shape not in ((), (3,)):
        raise ValueError(f"background: expected a scalar or 3 values (RGB), got shape {tuple(bg.shape)}")
    textures = _appearance("texture", raw["texture"], meshes, "texture") if "texture" in raw else [None] * M
    vcolors = _appearance("vertex_colors", raw["vertex_colors"], meshes, "vertex_colors") \
        if "vertex_colors" in raw else [None] * M
    every = list(values.values()) + [x for v in lists.values() for x in v if isinstance(x, torch.Tensor)] + \
        [x for x in textures + vcolors if x is not None] + ([bg] if isinstance(background, torch.Tensor) else [])
    # values that were not tensors (lists, numpy arrays) count as the default dtype, like Python numbers do
    given = [raw[k] for k in raw] + ([background] if isinstance(background, torch.Tensor) else [])
    dtype = result_dtype([x if isinstance(x, torch.Tensor) else torch.empty(0) for x in given
                          if not (isinstance(x, (list, tuple)) and any(isinstance(e, torch.Tensor) for e in x))]
                         + [x for v in lists.values() for x in v if isinstance(x, torch.Tensor)])
    device = next((v.device for v in every if isinstance(v, torch.Tensor)), torch.device("cpu"))
    for x in every:
        if isinstance(x, torch.Tensor) and x.device != device:
            raise ValueError(f"params: tensors on {x.device} and {device}; put them on one device")

    specs = _specs(M, V, L, len(point), len(directional))
    forms, sizes = {}, {}
    for k, v in values.items():
        count, width, what, shared, greys = specs[k]
        if count == 0:
            raise ValueError(f"params[{k!r}]: the scene has no {what}")
        forms[k] = _items(k, v, count, width, what, shared, greys, meshes[0] if M == 1 else None)
        if forms[k][0] is not None:
            sizes[k] = forms[k][0]
    B = max(sizes.values()) if sizes else 1
    for k, b in sizes.items():
        if b != B:
            other = next(o for o, ob in sizes.items() if ob == B)
            raise ValueError(f"params[{k!r}]: batch size {b} differs from the batch size {B} of params[{other!r}]")
    bg = bg.to(device="cpu", dtype=F64).reshape(1, -1).expand(B, 3).contiguous()  # a tensor's: this call's alone
    if not isinstance(background, torch.Tensor):
        _internal(bg)
    layout = _Layout(tuple(point), tuple(directional), forms, B, dtype, device, bg)
    return _assemble(layout, values, lists, textures, vcolors, meshes, lights, cameras, direct), layout


@dataclass(frozen=True)
class _Layout:
    """What resolve() finds from the params' keys, shapes, dtypes and devices and the scene's counts
    alone: the same for every step of a render loop, so kept per such signature (resolve)."""

    point: tuple         # indices of the point lights
    directional: tuple   # and of the directional ones
    forms: dict          # per tensor value: (B or None, shape, full) of _items
    B: int
    dtype: torch.dtype
    device: torch.device
    bg: torch.Tensor     # the background, float64 (B, 3)


# The poses a node may take as the user gave them (Resolved.direct), by their index in Resolved.tensors.
DIRECT_KEYS = {"rotation": 0, "translation": 1, "camera_rotation": 5, "camera_translation": 6}


def _eager_reverse() -> bool:
    """Plain eager autograd: no torch.compile trace, torch.func transform or forward-mode AD."""
    return not torch.compiler.is_compiling() and not _transform_active() and not _forward_ad_active()


def _takes_direct(v, shape, full, B) -> bool:
    """Whether the render's node may take params value v itself (its cast, reshape, Rodrigues map and a
    camera's composition with its own pose made inside the node, not as autograd nodes of their own), in
    eager reverse mode: a plain CPU float tensor that needs no expand."""
    return shape == full and shape[0] == B and v.requires_grad and v.device.type == "cpu" and \
        v.dtype in (torch.float32, F64)


def _assemble(layout: _Layout, values, lists, textures, vcolors, meshes, lights, cameras, direct=False) -> Resolved:
    """The kernels' tensors from params values of that layout (torch ops: differentiable); `direct`: see resolve."""
    M, L, V, B = len(meshes), len(lights), len(cameras), layout.B
    point, directional = layout.point, layout.directional
    taken = {}  # Resolved.direct
    direct = direct and _eager_reverse()

    def to64(x):
        return x.to(device="cpu", dtype=F64)

    items, rotations = {}, {}
    mesh_rows = [[False] * M]
    for k, v in values.items():
        b, shape, full = layout.forms[k]
        if direct and k in DIRECT_KEYS and _takes_direct(v, shape, full, B):
            if k in ROTATION_KEYS:
                items[k], J = _rodrigues_kernel(v, shape)
            else:
                items[k], J = _in_layout(v.detach(), shape, full), None
            taken[DIRECT_KEYS[k]] = [v, J, None]
        elif k in ROTATION_KEYS:  # cast and reshaped inside the rotation's one node
            rotations[k] = (v, shape, full)
        else:
            items[k] = _in_layout(v, shape, full)
        if k in MESH_KEYS:
            mesh_rows.append(_rows_tracked(v, M) if b is None else [_tracked(v)] * M)
    defaults = {"translation": lambda m: torch.zeros(3, dtype=F64), "rotation": lambda m: torch.zeros(3, dtype=F64),
                "albedo": lambda m: meshes[m]._albedo_t}
    for k, v in lists.items():
        rows, tracked = _per_mesh_list(k, v, meshes, defaults[k])
        stacked = torch.stack([to64(r) for r in rows])[None]
        if k in ROTATION_KEYS:
            rotations[k] = (stacked, (1, M, 3), (1, M, 3))
        else:
            items[k] = stacked
        mesh_rows.append(tracked)
    for x_m, (tex, vc) in enumerate(zip(textures, vcolors)):
        mesh_rows.append([m == x_m and any(x is not None and _tracked(x) for x in (tex, vc)) for m in range(M)])

    def batched(x, tail):  # (B, *tail) from (1, *tail) or (B, *tail)
        return x if x.shape[0] == B else x.expand((B,) + tuple(tail))

    def rotation(key, count):  # (B, count, 3, 3) matrices
        v, shape, full = rotations[key]
        R = rotation_matrices(v, shape)
        if shape != full:
            R = R.expand(full + (3,))
        return batched(R, (count, 3, 3))

    k = _scene_constants(meshes, lights, cameras)

    def lead(x):  # a constant with its leading axis of 1, for B poses
        return x if B == 1 else x.expand((B,) + tuple(x.shape[1:]))

    t = batched(items["translation"], (M, 3)) if "translation" in items else lead(k.t)
    R = rotation("rotation", M) if "rotation" in rotations else items["rotation"] if "rotation" in items else lead(k.R)
    albedo = batched(items["albedo"], (M, 3)) if "albedo" in items else lead(k.albedo)
    vec = lead(k.light_vec)
    for key, idx in (("light_position", point), ("light_direction", directional)):
        if key in items:
            rows = batched(items[key], (len(idx), 3))
            cols = [rows[:, idx.index(i)] if i in idx else vec[:, i] for i in range(L)]
            vec = torch.stack(cols, 1)
    light_I = batched(items["light_intensity"], (L, 3)) if "light_intensity" in items else lead(k.light_I)
    cam_R, cam_t = lead(k.cam_R), lead(k.cam_t)
    if "camera_rotation" in rotations:
        cam_R = rotation("camera_rotation", V) @ cam_R
    elif "camera_rotation" in items:  # taken directly: the node applies the product's backward too
        taken[DIRECT_KEYS["camera_rotation"]][2] = cam_R
        cam_R = items["camera_rotation"] @ cam_R
    if "camera_translation" in items:
        cam_t = cam_t + batched(items["camera_translation"], (V, 3))
    intr = lead(k.intr)
    if "camera_focal" in items or "camera_principal" in items:
        focal = batched(items["camera_focal"], (V, 2)) if "camera_focal" in items else intr[..., :2].expand(B, V, 2)
        principal = batched(items["camera_principal"], (V, 2)) if "camera_principal" in items else \
            intr[..., 2:].expand(B, V, 2)
        intr = torch.cat([focal, principal], -1)
    background = layout.bg
    mesh_grad = tuple(any(rows[m] for rows in mesh_rows) for m in range(M))
    tensors = [R, t, albedo, vec, light_I, cam_R, cam_t, intr, background]
    def given(x):  # an empty tensor each (autograd.Function inputs must be distinct) where the mesh's own is used
        return torch.zeros(0, dtype=F64) if x is None else to64(x)

    return Resolved([x.contiguous() for x in tensors], [given(x) for x in textures], [given(x) for x in vcolors],
                    any(f[0] is not None for f in layout.forms.values()), layout.dtype, layout.device, mesh_grad,
                    direct=taken or None)
