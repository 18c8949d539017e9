// pybind11 bindings: convert arrays to the C++ structs, release the GIL,
// call the integrator. No rendering logic lives here. Inputs are validated
// in Python (torchigd/_checks.py); the shape checks below only guard memory.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <stdexcept>
#include <string>

#include "embree_scene.h"
#include "integrator.h"
#include "ray_query.h"

namespace py = pybind11;
using namespace tigd;

namespace {

using DArray = py::array_t<double, py::array::c_style | py::array::forcecast>;

const double* data_of(const DArray& a, py::ssize_t size, const char* name) {
    if (a.size() != size)
        throw std::invalid_argument(std::string(name) + ": expected " + std::to_string(size) + " values, got " +
                                    std::to_string(a.size()));
    return a.data();
}

void copy_into(std::vector<double>& dst, const DArray& a, const char* name) {
    const double* p = data_of(a, static_cast<py::ssize_t>(dst.size()), name);
    std::copy(p, p + dst.size(), dst.begin());
}

ParamSet make_params(int meshes, int lights, const DArray& R, const DArray& t, const DArray& albedo,
                     const DArray& light_pos, const DArray& light_I, const DArray& cam_R, const DArray& cam_t) {
    if (lights > kMaxLights) throw std::invalid_argument("at most 64 lights are supported");
    ParamSet p;
    p.resize(meshes, lights);
    copy_into(p.R, R, "R");
    copy_into(p.t, t, "t");
    copy_into(p.albedo, albedo, "albedo");
    copy_into(p.light_pos, light_pos, "light_pos");
    copy_into(p.light_I, light_I, "light_I");
    std::copy_n(data_of(cam_R, 9, "cam_R"), 9, p.cam_R);
    std::copy_n(data_of(cam_t, 3, "cam_t"), 3, p.cam_t);
    return p;
}

py::dict params_to_dict(const ParamSet& p) {
    auto arr = [](const double* d, std::vector<py::ssize_t> shape) {
        py::array_t<double> a(shape);
        std::copy_n(d, a.size(), a.mutable_data());
        return a;
    };
    const py::ssize_t M = p.num_meshes, L = p.num_lights;
    py::dict out;
    out["R"] = arr(p.R.data(), {M, 3, 3});
    out["t"] = arr(p.t.data(), {M, 3});
    out["albedo"] = arr(p.albedo.data(), {M, 3});
    out["light_pos"] = arr(p.light_pos.data(), {L, 3});
    out["light_I"] = arr(p.light_I.data(), {L, 3});
    out["cam_R"] = arr(p.cam_R, {3, 3});
    out["cam_t"] = arr(p.cam_t, {3});
    return out;
}

py::array_t<double> to_image(const std::vector<double>& img, const Settings& s) {
    py::array_t<double> a({s.intr.height, s.intr.width, 3});
    std::copy(img.begin(), img.end(), a.mutable_data());
    return a;
}

// Called by the waiting thread every 50 ms: Ctrl-C cancels the render.
bool poll_signals() {
    py::gil_scoped_acquire gil;
    return PyErr_CheckSignals() != 0;
}

// Runs f without the GIL; a cancelled run re-raises the pending Python signal error.
template <class F>
auto run_released(F&& f) -> decltype(f(Poll())) {
    try {
        py::gil_scoped_release release;
        return f(Poll(poll_signals));
    } catch (const Cancelled&) {
        throw py::error_already_set();
    }
}

struct Records {
    std::vector<HitRecord> recs;
};

}  // namespace

PYBIND11_MODULE(_tracer, m) {
    m.doc() = "torchigd's C++ tracer and interior-gradient kernels (Embree 3)";

    py::class_<MeshBVH, std::shared_ptr<MeshBVH>>(m, "MeshBVH")
        .def(py::init([](DArray vertices, py::array_t<int64_t, py::array::c_style | py::array::forcecast> faces) {
                 if (vertices.ndim() != 2 || vertices.shape(1) != 3) throw std::invalid_argument("vertices: (V, 3)");
                 if (faces.ndim() != 2 || faces.shape(1) != 3) throw std::invalid_argument("faces: (F, 3)");
                 const int64_t nv = vertices.shape(0), nf = faces.shape(0);
                 for (int64_t i = 0; i < 3 * nf; ++i)
                     if (faces.data()[i] < 0 || faces.data()[i] >= nv) throw std::invalid_argument("faces: index out of range");
                 py::gil_scoped_release release;
                 return std::make_shared<MeshBVH>(vertices.data(), nv, faces.data(), nf);
             }),
             py::arg("vertices"), py::arg("faces"))
        .def_property_readonly("num_faces", &MeshBVH::num_faces)
        .def_property_readonly("num_edges", [](const MeshBVH& m) { return m.edges().size_edges(); },
                               "edges of the welded mesh with one or two faces")
        .def_property_readonly("num_welded_vertices", [](const MeshBVH& m) { return m.edges().point.size(); })
        .def_property_readonly("num_non_manifold_edges", [](const MeshBVH& m) { return m.edges().non_manifold; })
        .def_property_readonly("is_convex", [](const MeshBVH& m) { return m.edges().convex; },
                               "closed, connected and convex: cannot occlude or shadow itself")
        .def_property_readonly("is_planar", [](const MeshBVH& m) { return m.edges().planar; },
                               "all vertices in one plane: cannot occlude or shadow itself");
    m.def("live_bvh_count", &MeshBVH::live_count, "mesh BVHs alive in the process");
    m.def("device_alive", &Device::alive, "whether the shared Embree device exists");

    py::class_<Settings>(m, "Settings")
        .def(py::init([](int width, int height, double fx, double fy, double cx, double cy, int filter, int spp,
                         uint64_t seed, DArray background, DArray pivots, std::vector<double> mesh_size,
                         double light_rmin_rel, double ray_eps_rel, double grazing_cos, int threads,
                         bool primary_edges, bool shadow_edges, double edge_spp, std::vector<uint8_t> primary_meshes,
                         std::vector<uint8_t> shadow_meshes, std::vector<int> intersection_pairs) {
                 Settings s;
                 s.intr = Intrinsics{width, height, fx, fy, cx, cy};
                 s.filter = Filter::make(filter);
                 s.spp = spp;
                 s.seed = seed;
                 std::copy_n(data_of(background, 3, "background"), 3, s.background);
                 s.pivots.assign(pivots.data(), pivots.data() + pivots.size());
                 s.light_rmin_rel = light_rmin_rel;
                 s.ray_eps_rel = ray_eps_rel;
                 s.grazing_cos = grazing_cos;
                 s.threads = threads;
                 s.primary_edges = primary_edges;
                 s.shadow_edges = shadow_edges;
                 s.edge_spp = edge_spp;
                 const size_t M = s.pivots.size() / 3;
                 if ((!primary_meshes.empty() && primary_meshes.size() != M) ||
                     (!shadow_meshes.empty() && shadow_meshes.size() != M))
                     throw std::invalid_argument("primary_meshes / shadow_meshes: one flag per mesh");
                 if (mesh_size.size() != M) throw std::invalid_argument("mesh_size: one value per mesh");
                 if (intersection_pairs.size() % 2) throw std::invalid_argument("intersection_pairs: pairs of mesh ids");
                 for (int i : intersection_pairs)
                     if (i < 0 || static_cast<size_t>(i) >= M) throw std::invalid_argument("intersection_pairs: bad mesh id");
                 s.mesh_size = std::move(mesh_size);
                 s.intersection_pairs = std::move(intersection_pairs);
                 s.primary_meshes = std::move(primary_meshes);
                 s.shadow_meshes = std::move(shadow_meshes);
                 return s;
             }),
             py::arg("width"), py::arg("height"), py::arg("fx"), py::arg("fy"), py::arg("cx"), py::arg("cy"),
             py::arg("filter"), py::arg("spp"), py::arg("seed"), py::arg("background"), py::arg("pivots"),
             py::arg("mesh_size"), py::arg("light_rmin_rel"), py::arg("ray_eps_rel"), py::arg("grazing_cos"),
             py::arg("threads"), py::arg("primary_edges") = false, py::arg("shadow_edges") = false,
             py::arg("edge_spp") = 4.0, py::arg("primary_meshes") = std::vector<uint8_t>{},
             py::arg("shadow_meshes") = std::vector<uint8_t>{}, py::arg("intersection_pairs") = std::vector<int>{})
        .def_property_readonly("band", [](const Settings& s) { return s.filter.band(); });

    py::class_<ParamSet>(m, "ParamSet")
        .def(py::init(&make_params), py::arg("meshes"), py::arg("lights"), py::arg("R"), py::arg("t"),
             py::arg("albedo"), py::arg("light_pos"), py::arg("light_I"), py::arg("cam_R"), py::arg("cam_t"))
        .def("as_dict", &params_to_dict);

    py::class_<Records>(m, "Records")
        .def("__len__", [](const Records& r) { return r.recs.size(); })
        .def_property_readonly("x_rest", [](const Records& r) {
            py::array_t<double> a({static_cast<py::ssize_t>(r.recs.size()), py::ssize_t{3}});
            for (size_t i = 0; i < r.recs.size(); ++i)
                for (int k = 0; k < 3; ++k) a.mutable_data()[3 * i + k] = r.recs[i].x_rest[k];
            return a;
        })
        .def_property_readonly("mesh", [](const Records& r) {
            py::array_t<int32_t> a(static_cast<py::ssize_t>(r.recs.size()));
            for (size_t i = 0; i < r.recs.size(); ++i) a.mutable_data()[i] = r.recs[i].mesh;
            return a;
        });

    auto check_mesh_count = [](const std::vector<std::shared_ptr<MeshBVH>>& meshes, const ParamSet& p) {
        if (static_cast<int>(meshes.size()) != p.num_meshes) throw std::invalid_argument("params: mesh count mismatch");
    };
    auto check_image = [](const DArray& a, const Settings& s) {
        return data_of(a, static_cast<py::ssize_t>(s.intr.width) * s.intr.height * 3, "grad_image");
    };

    py::class_<SampleCache, std::shared_ptr<SampleCache>>(m, "SampleCache")
        .def_property_readonly("bytes", &SampleCache::bytes);

    // cache_bytes > 0: also return a SampleCache of the hits (up to that many bytes) for the backward
    // float32: the image comes back as float32 (accumulated in float64 all the same)
    m.def("render_image", [=](std::vector<std::shared_ptr<MeshBVH>> meshes, const Settings& s, const ParamSet& p,
                              size_t cache_bytes, bool float32) {
        check_mesh_count(meshes, p);
        std::shared_ptr<SampleCache> cache;
        const std::vector<py::ssize_t> shape{s.intr.height, s.intr.width, 3};
        py::array img = float32 ? py::array(py::array_t<float>(shape)) : py::array(py::array_t<double>(shape));
        ImageOut out;
        if (float32) out.f32 = static_cast<float*>(img.mutable_data());
        else out.f64 = static_cast<double*>(img.mutable_data());
        run_released([&](const Poll& poll) {
            Integrator integrator(meshes, s, p);
            if (cache_bytes > 0) cache = std::make_shared<SampleCache>(integrator.num_bands(), cache_bytes);
            integrator.image(poll, cache.get(), out);
            return 0;
        });
        return py::make_tuple(img, cache);
    }, py::arg("meshes"), py::arg("settings"), py::arg("params"), py::arg("cache_bytes") = 0, py::arg("float32") = false);
    m.def("render_tangent", [=](std::vector<std::shared_ptr<MeshBVH>> meshes, const Settings& s, const ParamSet& p,
                                const ParamSet& d, std::shared_ptr<SampleCache> cache) {
        check_mesh_count(meshes, p);
        return to_image(
            run_released([&](const Poll& poll) { return Integrator(meshes, s, p).tangent(d, poll, cache.get()); }), s);
    }, py::arg("meshes"), py::arg("settings"), py::arg("params"), py::arg("direction"), py::arg("cache") = nullptr);
    m.def("render_gradient", [=](std::vector<std::shared_ptr<MeshBVH>> meshes, const Settings& s, const ParamSet& p,
                                 DArray grad_image, std::shared_ptr<SampleCache> cache) {
        check_mesh_count(meshes, p);
        const double* g = check_image(grad_image, s);
        return params_to_dict(run_released(
            [&](const Poll& poll) { return Integrator(meshes, s, p).gradient(g, poll, cache.get()); }));
    }, py::arg("meshes"), py::arg("settings"), py::arg("params"), py::arg("grad_image"), py::arg("cache") = nullptr);
    m.def("trace_records", [=](std::vector<std::shared_ptr<MeshBVH>> meshes, const Settings& s, const ParamSet& p) {
        check_mesh_count(meshes, p);
        Records r;
        r.recs = run_released([&](const Poll& poll) { return Integrator(meshes, s, p).records(poll); });
        return r;
    });
    m.def("edge_counts", [=](std::vector<std::shared_ptr<MeshBVH>> meshes, const Settings& s, const ParamSet& p) {
        check_mesh_count(meshes, p);
        const EdgeCounts c = run_released([&](const Poll& poll) { return Integrator(meshes, s, p).edge_counts(poll); });
        py::dict d;
        d["primary_edges"] = c.primary_edges; d["primary_samples"] = c.primary_samples; d["primary_kept"] = c.primary_kept;
        d["intersection_segments"] = c.intersection_segments; d["intersection_samples"] = c.intersection_samples;
        d["intersection_kept"] = c.intersection_kept;
        d["shadow_edges"] = c.shadow_edges; d["shadow_samples"] = c.shadow_samples; d["shadow_kept"] = c.shadow_kept;
        return d;
    });
    m.def("trace_rays_only", [=](std::vector<std::shared_ptr<MeshBVH>> meshes, const Settings& s, const ParamSet& p) {
        check_mesh_count(meshes, p);
        return run_released([&](const Poll& poll) { return Integrator(meshes, s, p).rays_only(poll); });
    });
    m.def("intersect", [](std::vector<std::shared_ptr<MeshBVH>> meshes, const ParamSet& p, DArray pivots,
                          int threads, DArray origins, DArray directions) {
        if (static_cast<int>(meshes.size()) != p.num_meshes) throw std::invalid_argument("params: mesh count mismatch");
        const py::ssize_t n = origins.size() / 3;
        const double* o = data_of(origins, 3 * n, "origins");
        const double* d = data_of(directions, 3 * n, "directions");
        const std::vector<double> piv(pivots.data(), pivots.data() + 3 * p.num_meshes);
        data_of(pivots, 3 * p.num_meshes, "pivots");
        RayHits hits = run_released([&](const Poll& poll) {
            TopLevel top(meshes, p, piv);
            return intersect_rays(top, o, d, n, threads, poll);
        });
        py::array_t<double> t(n);
        py::array_t<int32_t> mesh(n), face(n);
        std::copy(hits.t.begin(), hits.t.end(), t.mutable_data());
        std::copy(hits.mesh.begin(), hits.mesh.end(), mesh.mutable_data());
        std::copy(hits.face.begin(), hits.face.end(), face.mutable_data());
        return py::make_tuple(t, mesh, face);
    });
    m.def("filter_profile", [](int kind, DArray s) {
        const Filter f = Filter::make(kind);
        py::array_t<double> w(s.size()), dw(s.size());
        for (py::ssize_t i = 0; i < s.size(); ++i) f.eval(s.data()[i], w.mutable_data()[i], dw.mutable_data()[i]);
        return py::make_tuple(w, dw, f.radius);
    });
    m.def("point_light_term", [](DArray x, DArray n, DArray light, double rmin) {
        const LightTerm t = point_light_term(ParamSet::load_vec(data_of(x, 3, "x")), ParamSet::load_vec(data_of(n, 3, "n")),
                                             ParamSet::load_vec(data_of(light, 3, "light")), rmin);
        return py::make_tuple(t.g, std::vector<double>{t.dg_dx.x, t.dg_dx.y, t.dg_dx.z},
                              std::vector<double>{t.dg_dn.x, t.dg_dn.y, t.dg_dn.z});
    });
    m.def("shade_image", [](const Records& r, const Settings& s, const ParamSet& p) {
        return to_image(run_released([&](const Poll& poll) { return shade_image(r.recs, s, p, poll); }), s);
    });
    m.def("shade_tangent", [](const Records& r, const Settings& s, const ParamSet& p, const ParamSet& d) {
        return to_image(run_released([&](const Poll& poll) { return shade_tangent(r.recs, s, p, d, poll); }), s);
    });
    m.def("shade_gradient", [=](const Records& r, const Settings& s, const ParamSet& p, DArray grad_image) {
        const double* g = check_image(grad_image, s);
        return params_to_dict(run_released([&](const Poll& poll) { return shade_gradient(r.recs, s, p, g, poll); }));
    });
}
