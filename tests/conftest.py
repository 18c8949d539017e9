import os

import numpy as np
import pytest
import torch
import trimesh

import torchigd

DATA = os.path.join(os.path.dirname(__file__), "..", "examples", "data")


@pytest.fixture(scope="session")
def bunny():
    return torchigd.Mesh.load(os.path.join(DATA, "bunny.obj"))


@pytest.fixture(scope="session")
def bunny_trimesh():
    return trimesh.load(os.path.join(DATA, "bunny.obj"), force="mesh", process=False)


@pytest.fixture(scope="session")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=4)
    return torchigd.Mesh(s.vertices, s.faces)


def bunny_view(mesh, size=64):
    """Camera and light framing a mesh from +z."""
    lo, hi = mesh.bounds()
    c, d = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cam = torchigd.Camera.look_at(eye=c + np.array([0, 0, 2.2 * d]), target=c, fov=30, width=size, height=size)
    light = torchigd.PointLight(position=c + d * np.array([1.0, 2.0, 3.0]), intensity=20 * d * d)
    return cam, [light]


def sphere_view(size=64):
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=size, height=size)
    return cam, [torchigd.PointLight(position=(2, 3, 4), intensity=30.0)]


def smooth_weight(h, w, seed=0):
    """A smooth RGB weight image for scalar losses sum(w * I)."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    rng = np.random.default_rng(seed)
    a = rng.uniform(1, 3, size=3)
    chans = [np.sin(a[0] * 3 * xx + 1) * np.cos(2 * yy), np.cos(a[1] * 2 * xx), yy * a[2]]
    return torch.tensor(np.stack(chans, -1))


@pytest.fixture
def kernel_constant(monkeypatch):
    """set(name, value): a torchigd._op constant (GRAZING_COS, LIGHT_RMIN_REL, SAMPLE_CACHE_MB, ...)
    for the renders that follow. Patched where it is read (torchigd.rendering re-exports copies),
    and the Settings kept per call config are dropped, before and after, since they hold it."""
    from torchigd import _op

    def set_(name, value):
        assert hasattr(_op, name), name
        monkeypatch.setattr(_op, name, value)
        _op._kept_settings.cache_clear()

    yield set_
    _op._kept_settings.cache_clear()


@pytest.fixture
def no_pending_hits():
    """Drops the hits kept by earlier tests' renders that were never differentiated: a test that
    counts kept bytes would otherwise see its own render evict them (_op._keep)."""
    from torchigd import _op

    with _op._lock:
        _op._caches.clear()
        _op._cached[0] = 0


@pytest.fixture
def ctrl_c():
    """Ctrl-C delivered as KeyboardInterrupt during the test, even when pytest was started in the
    background of a non-interactive shell (which starts it with SIGINT ignored, so that
    _thread.interrupt_main would do nothing)."""
    import signal

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)
