"""explain(): which gradient terms a render gets, why, and what they cost."""
from __future__ import annotations

from dataclasses import dataclass

from . import _checks
from .params import KEYS, resolve, split_batch
from .rendering import _paramset, _settings, _tracer, choose_terms
from .scene import as_light_list, as_mesh_list
from .terms import check_terms, differentiated

# params keys -> the resolved tensors they move
_RESOLVED = {"translation": "t", "rotation": "R", "camera_translation": "cam_t", "camera_rotation": "cam_R",
             "albedo": "albedo", "light_intensity": "light_I", "light_position": "light_pos"}


@dataclass
class Explanation:
    terms: list          # e.g. ["interior", "primary"]
    reasons: list        # one line per decision
    differentiated: list  # the params keys treated as differentiated
    edges: dict          # boundary edges and samples the backward uses (see __str__)

    def __str__(self):
        e = self.edges
        lines = [f"terms: {', '.join(self.terms)} (differentiated: {', '.join(self.differentiated) or 'nothing'})"]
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


def explain(meshes, cam, params=None, lights=(), *, terms="auto", wrt=None, spp=16, seed=0, filter="gaussian",
            background=0.0, edge_spp=4.0) -> Explanation:
    """Reports the gradient terms ``render`` computes for this scene, and why.

    Args:
        meshes, cam, params, lights, terms, spp, seed, filter, background, edge_spp: as for ``render``.
        wrt: params keys to treat as differentiated. Default: the keys whose tensors require grad
            (or carry a forward-mode tangent); if none do, every key present in ``params``.

    Returns:
        An Explanation; ``print`` it for a readable report.
    """
    meshes = as_mesh_list(meshes)
    lights = as_light_list(lights)
    terms = check_terms(terms)
    edge_spp = _checks.non_negative_float(edge_spp, "edge_spp", _checks.MAX_SPP)
    params = dict(params or {})
    if split_batch(params, len(meshes), len(lights))[0] is not None:
        raise ValueError("params: explain takes unbatched params (explain one batch element)")
    if wrt is None:
        wrt = [k for k, v in params.items() if differentiated(v)] or list(params)
    wrt = [wrt] if isinstance(wrt, str) else list(wrt)
    for k in wrt:
        if k not in KEYS:
            raise ValueError(f"wrt: {k!r} is not a params key (expected some of {list(KEYS)})")
    r = resolve({k: v.detach() for k, v in params.items()}, meshes, lights, cam)
    choice = choose_terms(terms, meshes, lights, r, moving={_RESOLVED[k] for k in wrt})
    settings = _settings(meshes, cam, spp, seed, filter, background, None, choice, edge_spp)
    edges = dict(_tracer().edge_counts([m.bvh for m in meshes], settings, _paramset(r.tensors())))
    return Explanation(choice.names, choice.reasons, wrt, edges)
