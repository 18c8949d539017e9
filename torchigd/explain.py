"""explain(): which gradient terms a render gets, why, and what they cost."""
from __future__ import annotations

from dataclasses import dataclass

from . import _checks, _op
from .params import KEYS, _tracked, resolve
from .rendering import _cameras, _config, _outputs, _seed
from .scene import as_light_list, as_mesh_list
from .terms import choose_for_call

# params keys -> the resolved tensors they move
RESOLVED = {"translation": "t", "rotation": "R", "albedo": "albedo", "camera_translation": "cam_t",
            "camera_rotation": "cam_R", "camera_focal": "intr", "camera_principal": "intr",
            "light_intensity": "light_I", "light_position": "light_vec", "light_direction": "light_vec",
            "texture": None, "vertex_colors": None}


@dataclass
class Explanation:
    terms: list           # e.g. ["interior", "primary"]
    reasons: list         # one line per decision
    differentiated: list  # the params keys treated as differentiated
    edges: dict           # boundary edges and samples the backward uses, summed over views (see __str__)
    outputs: tuple = ("rgb",)

    def __str__(self):
        e = self.edges
        lines = [f"terms: {', '.join(self.terms)} (differentiated: {', '.join(self.differentiated) or 'nothing'}; "
                 f"outputs: {', '.join(self.outputs)})"]
        lines += [f"  - {r}" for r in self.reasons]
        if "primary" in self.terms:
            lines.append(f"  primary: {e['primary_edges']} silhouette edges, {e['primary_samples']} samples, "
                         f"{e['primary_kept']} with a surface behind them")
        if e.get("intersection_segments"):
            lines.append(f"  intersections: {e['intersection_segments']} segments of curves where meshes meet, "
                         f"{e['intersection_samples']} samples, {e['intersection_kept']} visible")
        if "shadow" in self.terms:
            lines.append(f"  shadow: {e['shadow_edges']} light-silhouette edges, {e['shadow_samples']} samples, "
                         f"{e['shadow_kept']} on visible receivers")
        return "\n".join(lines)


def explain(meshes, cam, params=None, *, lights=(), terms="auto", wrt=None, spp=16, seed=0, filter="gaussian",
            background=0.0, threads=None, edge_spp=4.0, outputs=None, sampler="mirrored") -> Explanation:
    """Reports the gradient terms ``render`` computes for this scene, and why.

    Args:
        meshes, cam, params, lights, terms, spp, seed, filter, background, threads, edge_spp, outputs, sampler:
            as for ``render`` (the same keyword-only signature).
        wrt: params keys to treat as differentiated. Default: what render would treat so, the keys
            whose tensors require grad (or carry a forward-mode tangent); none: the interior term alone.

    Returns:
        An Explanation; ``print`` it for a readable report.
    """
    meshes = as_mesh_list(meshes)
    lights = as_light_list(lights)
    cams, _ = _cameras(cam)
    names = _outputs(outputs)
    params = dict(params or {})
    if wrt is None:
        wrt = [k for k, v in params.items() if hasattr(v, "requires_grad") and _tracked(v)]
        if hasattr(background, "requires_grad") and background.requires_grad:
            wrt.append("background")
    wrt = [wrt] if isinstance(wrt, str) else list(wrt)
    for k in wrt:
        if k not in KEYS and k != "background":
            raise ValueError(f"wrt: {k!r} is not a params key (expected some of {list(KEYS)} or 'background')")
    detached = {k: (v.detach() if hasattr(v, "detach") else v) for k, v in params.items()}
    r = resolve(detached, meshes, lights, cams, background.detach() if hasattr(background, "detach") else background)
    config = _config(meshes, lights, cams, names, spp, filter, threads, terms, edge_spp, r.dtype, r.mesh_grad,
                     sampler=sampler)
    moving = {RESOLVED.get(k, k) for k in wrt}
    needs = [k in moving for k in _op.TENSORS] + [False] * (2 * len(meshes))
    call = _op._Call(config, _seed(seed), r.tensors, r.textures, r.vertex_colors, needs=needs)
    choice = choose_for_call(call)
    counts = _op._tracer().edge_counts(call.bvhs(), call.settings(True), call.arrays(), call.looks())
    edges = {k: sum(c[k] for c in counts) for k in counts[0]}
    return Explanation(choice.names, choice.reasons, wrt, edges, names)
