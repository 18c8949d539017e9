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


class MitsubaScene:
    """mean(img^2) and its gradient with respect to a translation of one mesh,
    in Mitsuba 3 (direct_projective: sppc = spp, with sppp / sppi samples for
    its primary and indirect (shadow) visibility terms)."""

    def __init__(self, meshes, eye, target, fov, size, lights, moving, spp, sppp, sppi=0, sample_border=False):
        """meshes: list of dicts (vertices, faces, albedo; optional smooth: vertex normals instead of
        face normals; or filename: an OBJ with UVs, and texture: an sRGB image); lights: list of
        (position, scalar intensity). sample_border False: Mitsuba's silhouette term is wrong with
        it on for a Gaussian filter (it is scaled by (W+2b)(H+2b)/(WH), open Mitsuba PR #1954)."""
        import drjit as dr
        import mitsuba as mi
        import trimesh

        mi.set_variant("llvm_ad_rgb")
        mi.set_log_level(mi.LogLevel.Error)  # sppi warns when a scene has no indirect silhouettes (point lights)
        self.dr, self.mi = dr, mi
        self.tmp = tempfile.mkdtemp(prefix="tigd_mi_")
        scene = {
            "type": "scene",
            "integrator": {"type": "direct_projective", "sppc": spp, "sppp": sppp, "sppi": sppi},
            "sensor": {
                "type": "perspective", "fov": fov, "fov_axis": "x",
                "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, eye)),
                                                           target=list(map(float, target)), up=[0, 1, 0]),
                "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "gaussian"},
                         "pixel_format": "rgb", "sample_border": bool(sample_border)},
                "sampler": {"type": "independent", "sample_count": spp},
            },
        }
        for i, m in enumerate(meshes):
            if "filename" in m:
                kind, path = os.path.splitext(m["filename"])[1][1:], m["filename"]
            else:
                kind, path = "ply", os.path.join(self.tmp, f"mesh{i}.ply")
                trimesh.Trimesh(m["vertices"], m["faces"], process=False).export(path)
            if "texture" in m:
                reflectance = {"type": "bitmap", "filename": m["texture"], "filter_type": "bilinear",
                               "wrap_mode": "repeat"}
            else:
                reflectance = {"type": "rgb", "value": list(map(float, m["albedo"]))}
            scene[f"mesh{i}"] = {"type": kind, "filename": path, "face_normals": not m.get("smooth", False),
                                 "bsdf": {"type": "diffuse", "reflectance": reflectance}}
        for i, (pos, intensity) in enumerate(lights):
            scene[f"light{i}"] = {"type": "point", "position": list(map(float, pos)),
                                  "intensity": {"type": "rgb", "value": [float(intensity)] * 3}}
        self.scene = mi.load_dict(scene)
        self.params = mi.traverse(self.scene)
        self.key = f"mesh{moving}.vertex_positions"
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


def write_ply(mesh, path):
    """A torchigd Mesh as an ASCII PLY with its own vertex split, uv (flipped to Mitsuba's v-down PLY
    convention) and the shading normals torchigd uses (welded across UV seams), so that Mitsuba
    shades with the same normals rather than ones it recomputes per split vertex."""
    V, F = mesh.vertices, mesh.faces
    normals = np.zeros_like(V)
    normals[F.reshape(-1)] = mesh.corner_normals.reshape(-1, 3)
    uv = np.zeros((len(V), 2))
    if mesh.corner_uv is not None:
        uv[F.reshape(-1)] = mesh.corner_uv.reshape(-1, 2)
    with open(path, "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(V)}\n"
                + "".join(f"property float {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz", "u", "v"))
                + f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
        for p, n, t in zip(V, normals, uv):
            f.write(f"{p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {n[0]:.9g} {n[1]:.9g} {n[2]:.9g} {t[0]:.9g} {1 - t[1]:.9g}\n")
        for a in F:
            f.write(f"3 {a[0]} {a[1]} {a[2]}\n")


class MitsubaFramed(MitsubaScene):
    """A scene of common.framed_scene's description (one mesh, one point light)."""

    def __init__(self, desc, spp, sppp, **mesh_options):
        super().__init__([{**desc, **mesh_options}], desc["eye"], desc["target"], desc["fov"], desc["size"],
                         [(desc["light_pos"], desc["light_intensity"])], 0, spp, sppp)
