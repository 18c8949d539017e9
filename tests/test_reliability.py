"""Reliability: hostile mesh files, extreme sizes, concurrency, leaks, interruption."""
import builtins
import gc
import os
import sys
import threading
import time

import numpy as np
import pytest
import torch
import trimesh

import torchigd
from torchigd import _tracer

from conftest import DATA, sphere_view


# ---- mesh files -------------------------------------------------------------

def test_truncated_file(tmp_path):
    text = open(os.path.join(DATA, "bunny.obj")).read()
    cut = tmp_path / "cut.obj"
    cut.write_text(text[: len(text) // 3] + "\nf 1 2")  # cut inside the face list, last face broken
    try:
        mesh = torchigd.Mesh.load(cut)
    except ValueError as e:
        assert "path" in str(e)
    else:
        assert len(mesh.faces) > 0 and np.all(np.isfinite(mesh.vertices))


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb", "off"])
def test_binary_garbage(tmp_path, ext):
    rng = np.random.default_rng(0)
    p = tmp_path / f"garbage.{ext}"
    p.write_bytes(rng.integers(0, 256, size=5000, dtype=np.uint8).tobytes())
    with pytest.raises(ValueError, match="path"):
        torchigd.Mesh.load(p)


def test_quads_are_triangulated_and_nonmanifold_is_fine(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1 2 5\nf 1 2 5\n")  # a doubled face
    mesh = torchigd.Mesh.load(p)
    assert mesh.faces.shape[1] == 3 and len(mesh.faces) >= 3


def test_no_triangles(tmp_path):
    p = tmp_path / "points.obj"
    p.write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(ValueError, match="path"):
        torchigd.Mesh.load(p)


def test_only_the_given_file_is_read(tmp_path, monkeypatch):
    outside = tmp_path / "secret"
    outside.mkdir()
    (outside / "lib.mtl").write_text("newmtl m\nKd 1 0 0\nmap_Kd ../../etc/passwd\n")
    inner = tmp_path / "models"
    inner.mkdir()
    obj = inner / "m.obj"
    obj.write_text("mtllib ../secret/lib.mtl\nmtllib /etc/passwd\nusemtl m\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    gltf = inner / "m.gltf"
    gltf.write_text('{"asset": {"version": "2.0"}, "buffers": [{"uri": "../secret/lib.mtl", "byteLength": 10}]}')
    opened = []
    real_open = builtins.open

    def spy(file, *a, **k):
        opened.append(os.fspath(file) if not isinstance(file, int) else file)
        return real_open(file, *a, **k)

    monkeypatch.setattr(builtins, "open", spy)
    with pytest.raises(ValueError, match="outside the mesh's folder"):  # said, not silently skipped
        torchigd.Mesh.load(obj)
    try:
        torchigd.Mesh.load(gltf)
    except ValueError:
        pass
    monkeypatch.setattr(builtins, "open", real_open)
    assert set(opened) <= {os.fspath(obj), os.fspath(gltf)}, opened


def test_large_file_loads(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=7)  # 327,680 faces, ~20 MB as OBJ
    p = tmp_path / "big.obj"
    s.export(p)
    mesh = torchigd.Mesh.load(p)
    assert len(mesh.faces) == len(s.faces)
    with pytest.raises(ValueError, match="max_bytes"):
        torchigd.Mesh.load(p, max_bytes=1000)


# ---- extremes ---------------------------------------------------------------

def _finite_grad(mesh, cam, spp, size_loss=True):
    t = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=[torchigd.PointLight((2, 3, 4), 30.0)], spp=spp)
    img.square().sum().backward()
    assert torch.isfinite(img).all() and torch.isfinite(t.grad).all()
    return img, t.grad


def test_million_triangles():
    s = trimesh.creation.icosphere(subdivisions=8)  # 1,310,720 faces
    mesh = torchigd.Mesh(s.vertices, s.faces)
    cam, _ = sphere_view(64)
    img, g = _finite_grad(mesh, cam, 2)
    assert img.max() > 0 and g.abs().sum() > 0


@pytest.mark.parametrize("size, spp", [(1, 1), (1, 4096), (2048, 1), (9, 4096)])
def test_image_sizes_and_spp(sphere, size, spp):
    cam, _ = sphere_view(size)
    img, _ = _finite_grad(sphere, cam, spp)
    assert img.shape == (size, size, 3)


# ---- determinism and concurrency ----------------------------------------------

def _job(mesh, seed):
    cam, lights = sphere_view(40)
    t = torch.tensor([0.05 * seed, 0.0, 0.0], dtype=torch.float64, requires_grad=True)
    img = torchigd.render(mesh, cam, {"translation": t}, lights=lights, spp=4, seed=seed)
    img.square().sum().backward()
    return img.detach().clone(), t.grad.clone()


def test_a_forked_child_renders_with_its_own_workers(sphere):
    """The kernels keep worker threads between calls; a forked child has none of them
    and must start its own (not wait forever on the parent's)."""
    ref_img, ref_grad = _job(sphere, 3)  # the parent's pool exists from here on
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: render, report equality, leave without running pytest's teardown
        try:
            img, grad = _job(sphere, 3)
            ok = torch.equal(img, ref_img) and torch.equal(grad, ref_grad)
            os.write(write, b"1" if ok else b"0")
        finally:
            os._exit(0)
    os.close(write)
    deadline = time.time() + 60
    while os.waitpid(pid, os.WNOHANG) == (0, 0):
        if time.time() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            break
        time.sleep(0.05)
    got = os.read(read, 1)
    os.close(read)
    assert got == b"1", "the forked child hung or rendered something else"


def _allowed_cpus(tid):
    with open(f"/proc/self/task/{tid}/status") as f:
        line = next(x for x in f if x.startswith("Cpus_allowed_list:"))
    cpus = set()
    for part in line.split(":", 1)[1].strip().split(","):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


@pytest.mark.skipif(not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
                    reason="steering needs Linux and two CPUs")
def test_the_pools_workers_are_steered_off_the_calling_threads_cpu(sphere):
    """Linux may wake a worker on the CPU of the thread that woke it and leave another core idle
    (parallel.h: steer_workers); the workers must be kept off the CPU the calling thread is on."""
    everything = os.sched_getaffinity(0)
    _job(sphere, 1)  # the pool exists, with this thread's CPUs
    try:
        for cpu in sorted(everything)[:2]:
            os.sched_setaffinity(0, {cpu})  # this thread only (Linux): it now runs on `cpu`
            _job(sphere, 1)
            masks = [_allowed_cpus(tid) for tid in os.listdir("/proc/self/task")]
            assert everything - {cpu} in masks, f"no worker kept off CPU {cpu}: {masks}"
    finally:
        os.sched_setaffinity(0, everything)


def test_threads_match_serial(sphere):
    serial = [_job(sphere, s) for s in range(6)]
    results = [None] * 6
    errors = []

    def work(i):
        try:
            for _ in range(3):
                results[i] = _job(sphere, i)
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(6)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert not errors and not any(th.is_alive() for th in threads)
    for (a, ga), (b, gb) in zip(serial, results):
        assert torch.equal(a, b) and torch.equal(ga, gb)


# ---- leaks ------------------------------------------------------------------

def _rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_training_loop_does_not_leak(sphere):
    cam, lights = sphere_view(32)
    t = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([t], lr=1e-3)

    def step(i):
        opt.zero_grad()
        img = torchigd.render(sphere, cam, {"translation": t}, lights=lights, spp=2, seed=i)
        img.square().mean().backward()
        opt.step()

    for i in range(100):
        step(i)
    gc.collect()
    before = _rss_mb()
    for i in range(1000):
        step(i)
    gc.collect()
    assert _rss_mb() - before < 15


def test_embree_objects_released_with_meshes():
    gc.collect()
    base = _tracer.live_bvh_count()
    s = trimesh.creation.icosphere(subdivisions=2)
    meshes = [torchigd.Mesh(s.vertices, s.faces) for _ in range(3)]
    cam, lights = sphere_view(8)
    for m in meshes:
        torchigd.render(m, cam, {}, lights=lights, spp=1)
    assert _tracer.live_bvh_count() == base + 3
    del meshes, m
    gc.collect()
    assert _tracer.live_bvh_count() == base
    if base == 0:
        assert not _tracer.device_alive()


# ---- interruption -------------------------------------------------------------

def test_keyboard_interrupt_returns_quickly(sphere, ctrl_c):
    import _thread

    cam, lights = sphere_view(256)
    timer = threading.Timer(0.3, _thread.interrupt_main)
    timer.start()
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        torchigd.render(sphere, cam, {}, lights=lights, spp=4096)  # would take about a minute
    elapsed = time.perf_counter() - t0
    timer.join()
    assert elapsed < 0.3 + 1.0, elapsed
    img = torchigd.render(sphere, cam, {}, lights=lights, spp=1)  # the next call works
    assert torch.isfinite(img).all() and img.max() > 0
