"""Property-based fuzzing of the public API: every call returns finite values
or raises ValueError/TypeError naming the argument; nothing crashes or hangs."""
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import torchigd

SPECIAL = [0.0, -0.0, 1e-300, 1e-30, 1.0, -1.0, 1e15, 1e16, 1e30, 1e300, math.nan, math.inf, -math.inf]
DTYPES = [torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.int32, torch.int64, torch.bool,
          torch.complex64, torch.uint8]
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

_TRI = torchigd.Mesh([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], [[0, 1, 2]])
_CAM = torchigd.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), fov=50, width=6, height=5)
_LIGHT = torchigd.PointLight((0.5, 0.5, 2.0), 3.0)


@st.composite
def tensors(draw):
    shape = tuple(draw(st.lists(st.integers(0, 4), max_size=3)))
    dtype = draw(st.sampled_from(DTYPES))
    n = int(np.prod(shape)) if shape else 1
    vals = draw(st.lists(st.one_of(st.sampled_from(SPECIAL), st.floats(-10, 10)), min_size=n, max_size=n))
    arr = np.array(vals, dtype=np.float64).reshape(shape)
    with np.errstate(all="ignore"):
        if dtype.is_complex:
            return torch.tensor(arr, dtype=torch.float64).to(dtype)
        if dtype == torch.bool:
            return torch.tensor(np.nan_to_num(arr) != 0)
        if not dtype.is_floating_point:
            return torch.tensor(np.clip(np.nan_to_num(arr), -100, 100).astype(np.int64)).to(dtype)
        return torch.tensor(arr).to(dtype)


def _outcome(fn, name):
    """Runs fn; a raised error must be ValueError/TypeError mentioning `name`."""
    try:
        out = fn()
    except (ValueError, TypeError) as e:
        assert name in str(e), f"error does not name {name!r}: {e}"
        return None
    return out


@FUZZ
@given(key=st.sampled_from(torchigd.params.KEYS), value=tensors())
def test_fuzz_params(key, value):
    def run():
        p = {key: value.clone().requires_grad_(True) if value.is_floating_point() else value}
        img = torchigd.render(_TRI, _CAM, p, lights=[_LIGHT], spp=1)
        if img.requires_grad:
            img.double().square().sum().backward()
            g = p[key].grad
            assert g is None or bool(torch.isfinite(g).all()), "non-finite gradient"
        return img

    img = _outcome(run, "params")
    if img is not None:
        assert bool(torch.isfinite(img).all())


@FUZZ
@given(v=tensors(), f=tensors())
def test_fuzz_mesh(v, f):
    def run():
        mesh = torchigd.Mesh(v, f)
        return torchigd.render(mesh, _CAM, {}, lights=[_LIGHT], spp=1)

    try:
        img = run()
    except (ValueError, TypeError) as e:
        assert "vertices" in str(e) or "faces" in str(e), e
        return
    assert bool(torch.isfinite(img).all())


@FUZZ
@given(eye=st.lists(st.sampled_from(SPECIAL + [2.0, 3.0]), min_size=3, max_size=3),
       target=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
       fov=st.sampled_from([1e-300, 1e-6, 0.5, 45.0, 179.9, 180.0, -1.0, math.nan]),
       size=st.tuples(st.integers(-1, 9), st.integers(-1, 9)),
       light=st.lists(st.sampled_from(SPECIAL), min_size=3, max_size=3),
       intensity=st.sampled_from(SPECIAL))
def test_fuzz_camera_and_light(eye, target, fov, size, light, intensity):
    def run():
        cam = torchigd.Camera.look_at(eye=eye, target=target, fov=fov, width=size[0], height=size[1])
        lights = [torchigd.PointLight(light, intensity)]
        img = torchigd.render(_TRI, cam, {"translation": torch.zeros(3, dtype=torch.float64)}, lights=lights,
                              spp=2)
        return img

    try:
        img = run()
    except (ValueError, TypeError) as e:
        assert any(n in str(e) for n in ("eye", "target", "fov", "width", "height", "up", "position",
                                         "intensity", "params")), e
        return
    assert bool(torch.isfinite(img).all())


@FUZZ
@given(spp=st.one_of(st.integers(-3, 3), st.sampled_from([2**21, 1.0, "4", None])),
       seed=st.one_of(st.integers(-2, 2**64 + 5), st.sampled_from([1.5, "0", None])),
       filt=st.sampled_from(["gaussian", "tent", "box", "Gaussian", "", None, 3]),
       background=st.sampled_from([0.0, 1.0, (0.1, 0.2, 0.3), (1, 2), -1.0, math.nan, 1e40, "x"]))
def test_fuzz_render_options(spp, seed, filt, background):
    def run():
        return torchigd.render(_TRI, _CAM, {}, lights=[_LIGHT], spp=spp, seed=seed, filter=filt,
                               background=background)

    try:
        img = run()
    except (ValueError, TypeError) as e:
        assert any(n in str(e) for n in ("spp", "seed", "filter", "background")), e
        return
    assert bool(torch.isfinite(img).all())


def test_meta_and_other_devices():
    with pytest.raises(ValueError, match="translation.*meta"):
        torchigd.render(_TRI, _CAM, {"translation": torch.zeros(3, device="meta")}, spp=1)
