"""The independent bare-Embree baseline (bare_embree.cpp), compiled on first use with g++
into this folder and loaded through ctypes: it shares no code with torchigd."""
import ctypes
import os
import subprocess

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
_lib = None


def _load():
    global _lib
    if _lib is None:
        src, so = os.path.join(HERE, "bare_embree.cpp"), os.path.join(HERE, "bare_embree.so")
        if not os.path.exists(so) or os.path.getmtime(so) < os.path.getmtime(src):
            subprocess.run(["g++", "-O3", "-shared", "-fPIC", "-std=c++17", "-I/usr/include", src, "-o", so,
                            "-lembree3", "-lpthread"], check=True)
        lib = ctypes.CDLL(so)
        lib.probe_new.restype = ctypes.c_void_p
        lib.probe_new.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64]
        lib.probe_free.argtypes = [ctypes.c_void_p]
        lib.probe_run.restype = ctypes.c_int64
        lib.probe_run.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                                  ctypes.c_void_p, ctypes.c_int]
        _lib = lib
    return _lib


class BareEmbree:
    """A flat Embree scene of one mesh (world vertices): ``run(cam, light, spp)`` traces a render's
    primary rays (spp per pixel) and one shadow ray per hit facing the point light."""

    def __init__(self, vertices, faces):
        lib = _load()
        self._v = np.ascontiguousarray(vertices, dtype=np.float32)
        self._f = np.ascontiguousarray(faces, dtype=np.uint32)
        self._h = lib.probe_new(self._v.ctypes.data, len(self._v), self._f.ctypes.data, len(self._f))

    def run(self, cam, light_position, spp, threads=2) -> int:
        c = np.ascontiguousarray(np.concatenate([[cam.fx, cam.fy, cam.cx, cam.cy], cam.rotation.reshape(-1),
                                                 cam.position]), dtype=np.float64)
        lp = np.ascontiguousarray(light_position, dtype=np.float64)
        return int(_load().probe_run(self._h, c.ctypes.data, cam.width, cam.height, spp, lp.ctypes.data, threads))

    def __del__(self):
        if getattr(self, "_h", None):
            _load().probe_free(self._h)
            self._h = None
