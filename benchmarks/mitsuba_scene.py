"""The benchmark scene in Mitsuba 3 (llvm_ad_rgb, direct_projective), with a
differentiable translation of the mesh, for side-by-side runs."""
import os
import tempfile

import numpy as np

os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1")


def available():
    try:
        import drjit  # noqa: F401
        import mitsuba  # noqa: F401
    except Exception as exc:  # ImportError, or LLVM not found
        return str(exc)
    return None


class MitsubaBunny:
    """mean(img^2) and its gradient with respect to a translation of the mesh."""

    def __init__(self, desc, spp, sppp):
        import drjit as dr
        import mitsuba as mi
        import trimesh

        mi.set_variant("llvm_ad_rgb")
        self.dr, self.mi = dr, mi
        self.tmp = tempfile.mkdtemp(prefix="tigd_mi_")
        path = os.path.join(self.tmp, "bunny.ply")
        trimesh.Trimesh(desc["vertices"], desc["faces"], process=False).export(path)
        n = desc["size"]
        scene = {
            "type": "scene",
            "integrator": {"type": "direct_projective", "sppc": spp, "sppp": sppp, "sppi": 0},
            "sensor": {
                "type": "perspective", "fov": desc["fov"], "fov_axis": "x",
                "to_world": mi.ScalarTransform4f().look_at(origin=desc["eye"].tolist(), target=[0, 0, 0],
                                                           up=[0, 1, 0]),
                "film": {"type": "hdrfilm", "width": n, "height": n, "rfilter": {"type": "gaussian"},
                         "pixel_format": "rgb", "sample_border": True},
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "bunny": {"type": "ply", "filename": path, "face_normals": True,
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(desc["albedo"])}}},
            "light": {"type": "point", "position": desc["light_pos"].tolist(),
                      "intensity": {"type": "rgb", "value": [desc["light_intensity"]] * 3}},
        }
        self.scene = mi.load_dict(scene)
        self.params = mi.traverse(self.scene)
        self.key = "bunny.vertex_positions"
        self.v0 = dr.unravel(mi.Point3f, self.params[self.key])
        self.spp = spp

    def image(self, seed=0):
        img = self.mi.render(self.scene, spp=self.spp, seed=seed)
        self.dr.sync_thread()
        return np.array(img)

    def loss_fd(self, h, seed=0):
        """Central finite differences of mean(img^2) of Mitsuba's own renders, per axis."""
        dr, mi = self.dr, self.mi
        g = np.zeros(3)
        for axis in range(3):
            vals = []
            for sgn in (1, -1):
                t = [0.0, 0.0, 0.0]
                t[axis] = sgn * h[axis]
                self.params[self.key] = dr.ravel(self.v0 + mi.Vector3f(*t))
                self.params.update()
                img = np.array(mi.render(self.scene, self.params, spp=self.spp, seed=seed), dtype=np.float64)
                dr.sync_thread()
                vals.append((img ** 2).mean())
            g[axis] = (vals[0] - vals[1]) / (2 * h[axis])
        self.params[self.key] = dr.ravel(self.v0)
        self.params.update()
        return g

    def loss_and_grad(self, seed=0):
        dr, mi = self.dr, self.mi
        t = mi.Vector3f(0.0)
        dr.enable_grad(t)
        self.params[self.key] = dr.ravel(self.v0 + t)
        self.params.update()
        img = mi.render(self.scene, self.params, spp=self.spp, seed=seed)
        loss = dr.mean(dr.square(img), axis=None)
        dr.backward(loss)
        g = dr.grad(t)
        dr.sync_thread()
        return float(loss.array[0]) if hasattr(loss, "array") else float(loss[0]), np.array([g.x[0], g.y[0], g.z[0]])
