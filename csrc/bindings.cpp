// pybind11 bindings: convert arrays to the C++ structs, release the GIL,
// call the integrator. No rendering logic lives here. Inputs are validated
// in Python (torchigd/_checks.py); the shape checks below only guard memory.
//
// Parameters cross as a dict of float64 arrays with a leading batch axis B:
// R (B,M,3,3), t (B,M,3), albedo (B,M,3), light_vec (B,L,3), light_I (B,L,3),
// cam_R (B,V,3,3), cam_t (B,V,3), intr (B,V,4), background (B,3); tangents
// add a leading axis K, and gradients come back in the same layout.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cmath>
#include <stdexcept>
#include <string>

#include "embree_scene.h"
#include "hit_record.h"
#include "integrator.h"
#include "ray_query.h"
#include "rotation.h"

namespace py = pybind11;
using namespace tigd;

namespace {

using DArray = py::array_t<double, py::array::c_style | py::array::forcecast>;
using FArray = py::array_t<float, py::array::c_style | py::array::forcecast>;

const double* data_of(const DArray& a, py::ssize_t size, const char* name) {
    if (a.size() != size)
        throw std::invalid_argument(std::string(name) + ": expected " + std::to_string(size) + " values, got " +
                                    std::to_string(a.size()));
    return a.data();
}

struct Layout {
    int M, L, V;
};

// The leading count (B, or K*B for tangents) of a params dict, and its sizes.
ssize_t leading(const py::dict& d, Layout& lay, int extra_axes) {
    const DArray R = d["R"].cast<DArray>(), lv = d["light_vec"].cast<DArray>(), cR = d["cam_R"].cast<DArray>();
    if (R.ndim() != 3 + extra_axes || cR.ndim() != 3 + extra_axes || lv.ndim() != 2 + extra_axes)
        throw std::invalid_argument("params: arrays with the wrong number of axes");
    ssize_t n = 1;
    for (int a = 0; a < extra_axes; ++a) n *= R.shape(a);
    lay = Layout{static_cast<int>(R.shape(extra_axes)), static_cast<int>(lv.shape(extra_axes)),
                 static_cast<int>(cR.shape(extra_axes))};
    return n;
}

std::vector<ParamSet> params_from(const py::dict& d, int extra_axes, const char* what) {
    Layout lay;
    const ssize_t n = leading(d, lay, extra_axes);
    if (lay.L > kMaxLights) throw std::invalid_argument("at most 64 lights are supported");
    std::vector<ParamSet> out(n);
    auto fill = [&](const char* key, ssize_t per, auto&& dst) {
        const DArray a = d[key].cast<DArray>();
        const double* p = data_of(a, n * per, (std::string(what) + "['" + key + "']").c_str());
        for (ssize_t i = 0; i < n; ++i) dst(out[i], p + i * per);
    };
    for (ParamSet& p : out) p.resize(lay.M, lay.L, lay.V);
    fill("R", 9 * lay.M, [&](ParamSet& p, const double* s) { std::copy_n(s, p.R.size(), p.R.begin()); });
    fill("t", 3 * lay.M, [&](ParamSet& p, const double* s) { std::copy_n(s, p.t.size(), p.t.begin()); });
    fill("albedo", 3 * lay.M, [&](ParamSet& p, const double* s) { std::copy_n(s, p.albedo.size(), p.albedo.begin()); });
    fill("light_vec", 3 * lay.L,
         [&](ParamSet& p, const double* s) { std::copy_n(s, p.light_vec.size(), p.light_vec.begin()); });
    fill("light_I", 3 * lay.L, [&](ParamSet& p, const double* s) { std::copy_n(s, p.light_I.size(), p.light_I.begin()); });
    fill("cam_R", 9 * lay.V, [&](ParamSet& p, const double* s) { std::copy_n(s, p.cam_R.size(), p.cam_R.begin()); });
    fill("cam_t", 3 * lay.V, [&](ParamSet& p, const double* s) { std::copy_n(s, p.cam_t.size(), p.cam_t.begin()); });
    fill("intr", 4 * lay.V, [&](ParamSet& p, const double* s) { std::copy_n(s, p.intr.size(), p.intr.begin()); });
    fill("background", 3, [&](ParamSet& p, const double* s) { std::copy_n(s, 3, p.background); });
    return out;
}

// What Python asks of every image, read here in one pass over it while it is still in cache:
// whether all values are finite, and whether every pixel equals the background (rgb on: its
// first three channels equal the background rounded to the image's type; rgb off: all zero).
struct ImageSummary {
    bool finite = true, background_only = true;
};

template <class T>
ImageSummary summarize(const T* img, const Settings& s, const std::vector<ParamSet>& p) {
    ImageSummary out;
    const int C = s.channels.count;
    const bool rgb = s.channels.rgb == 0;  // rgb is the first output when there is one
    const size_t per = static_cast<size_t>(p[0].num_views) * s.height * s.width;
    for (size_t b = 0; b < p.size(); ++b) {
        const T bg[3] = {static_cast<T>(p[b].background[0]), static_cast<T>(p[b].background[1]),
                         static_cast<T>(p[b].background[2])};
        const T* x = img + b * per * C;
        for (size_t i = 0; i < per; ++i, x += C) {
            for (int c = 0; c < C; ++c) {
                out.finite &= std::isfinite(x[c]);
                if (!rgb) out.background_only &= x[c] == T(0);
                else if (c < 3) out.background_only &= x[c] == bg[c];
            }
        }
    }
    return out;
}

py::dict params_to_dict(const std::vector<ParamSet>& ps) {
    const ssize_t B = static_cast<ssize_t>(ps.size());
    const ParamSet& f = ps.at(0);
    const ssize_t M = f.num_meshes, L = f.num_lights, V = f.num_views;
    auto arr = [&](std::vector<py::ssize_t> shape, auto&& src) {
        py::array_t<double> a(shape);
        const ssize_t per = a.size() / B;
        for (ssize_t i = 0; i < B; ++i) std::copy_n(src(ps[i]), per, a.mutable_data() + i * per);
        return a;
    };
    py::dict out;
    out["R"] = arr({B, M, 3, 3}, [](const ParamSet& p) { return p.R.data(); });
    out["t"] = arr({B, M, 3}, [](const ParamSet& p) { return p.t.data(); });
    out["albedo"] = arr({B, M, 3}, [](const ParamSet& p) { return p.albedo.data(); });
    out["light_vec"] = arr({B, L, 3}, [](const ParamSet& p) { return p.light_vec.data(); });
    out["light_I"] = arr({B, L, 3}, [](const ParamSet& p) { return p.light_I.data(); });
    out["cam_R"] = arr({B, V, 3, 3}, [](const ParamSet& p) { return p.cam_R.data(); });
    out["cam_t"] = arr({B, V, 3}, [](const ParamSet& p) { return p.cam_t.data(); });
    out["intr"] = arr({B, V, 4}, [](const ParamSet& p) { return p.intr.data(); });
    out["background"] = arr({B, 3}, [](const ParamSet& p) { return p.background; });
    return out;
}

// One mesh's appearance arrays, kept alive (and typed) for the calls that use them.
struct Look {
    py::object corner_uv, corner_normal, face_color, vertex_color, texture;  // None or arrays
    bool texture32 = false;  // texture is float32 (a mesh's own), else float64
    bool nearest = false, grad_texture = false, grad_vertex_color = false;
    MeshLook view() const {
        MeshLook l;
        auto f = [](const py::object& o) { return o.is_none() ? nullptr : o.cast<FArray>().data(); };
        auto d = [](const py::object& o) { return o.is_none() ? nullptr : o.cast<DArray>().data(); };
        l.corner_uv = f(corner_uv);
        l.corner_normal = f(corner_normal);
        l.face_color = f(face_color);
        l.vertex_color = d(vertex_color);
        l.texture = texture32 ? nullptr : d(texture);
        l.texture32 = texture32 ? f(texture) : nullptr;
        if (!texture.is_none()) {
            const py::array t = texture.cast<py::array>();
            l.tex_h = static_cast<int>(t.shape(0));
            l.tex_w = static_cast<int>(t.shape(1));
        }
        l.nearest = nearest;
        l.grad_texture = grad_texture && l.texture != nullptr;  // gradients: of params' (float64) textures only
        l.grad_vertex_color = grad_vertex_color && !vertex_color.is_none();
        return l;
    }
};

// Checks the arrays' sizes against the meshes (memory safety only) and views them.
Appearance appearance_of(const MeshList& meshes, const std::vector<Look>& looks) {
    if (looks.size() != meshes.size()) throw std::invalid_argument("looks: one per mesh");
    Appearance a;
    for (size_t m = 0; m < meshes.size(); ++m) {
        const Look& k = looks[m];
        const int64_t F = meshes[m]->num_faces(), V = static_cast<int64_t>(meshes[m]->vertices().size() / 3);
        auto check = [](const py::object& o, int64_t n, const char* name, bool is_float) {
            if (o.is_none()) return;
            const int64_t size = is_float ? o.cast<FArray>().size() : o.cast<DArray>().size();
            if (size != n) throw std::invalid_argument(std::string(name) + ": wrong size");
        };
        check(k.corner_uv, F * 6, "corner_uv", true);
        check(k.corner_normal, F * 9, "corner_normal", true);
        check(k.face_color, F * 3, "face_color", true);
        check(k.vertex_color, V * 3, "vertex_color", false);
        if (!k.texture.is_none()) {
            const py::array t = k.texture.cast<py::array>();
            if (t.ndim() != 3 || t.shape(2) != 3 || t.shape(0) < 1 || t.shape(1) < 1)
                throw std::invalid_argument("texture: (H, W, 3)");
        }
        a.mesh.push_back(k.view());
    }
    return a;
}

// Tangents of the appearance arrays: per direction k a list (per mesh) of (texture or None, vertex colours or None).
struct LookTangents {
    std::vector<LookTangent> per_k;
    std::vector<DArray> keep;  // owns the converted arrays
    std::vector<const LookTangent*> pointers() const {
        std::vector<const LookTangent*> out;
        for (const LookTangent& t : per_k) out.push_back(&t);
        return out;
    }
};

LookTangents look_tangents_of(const py::object& obj, const MeshList& meshes, const Appearance& a, int K) {
    LookTangents lt;
    if (obj.is_none()) return lt;
    const py::list ks = obj.cast<py::list>();
    if (static_cast<int>(ks.size()) != K) throw std::invalid_argument("look tangents: one list per direction");
    lt.per_k.resize(K);
    for (int k = 0; k < K; ++k) {
        const py::list per_mesh = ks[k].cast<py::list>();
        if (per_mesh.size() != a.mesh.size()) throw std::invalid_argument("look tangents: one entry per mesh");
        LookTangent& t = lt.per_k[k];
        for (size_t m = 0; m < a.mesh.size(); ++m) {
            const py::tuple pair = per_mesh[m].cast<py::tuple>();
            auto take = [&](const py::object& o, int64_t n) -> const double* {
                if (o.is_none()) return nullptr;
                lt.keep.push_back(o.cast<DArray>());
                if (lt.keep.back().size() != n) throw std::invalid_argument("look tangent: wrong size");
                return lt.keep.back().data();
            };
            const MeshLook& l = a.mesh[m];
            t.texture.push_back(take(pair[0], static_cast<int64_t>(l.tex_w) * l.tex_h * 3));
            t.vertex_color.push_back(take(pair[1], static_cast<int64_t>(meshes[m]->vertices().size())));
        }
    }
    return lt;
}

py::list appearance_grads(const AppearanceGrad& g, size_t meshes) {
    py::list out;
    for (size_t m = 0; m < meshes; ++m) {
        py::object tex = py::none(), vc = py::none();
        for (int kind = 0; kind < 2; ++kind) {
            const std::vector<double>& src = g.target[2 * m + kind];
            if (src.empty()) continue;
            py::array_t<double> a(static_cast<py::ssize_t>(src.size()));
            std::copy(src.begin(), src.end(), a.mutable_data());
            (kind == 0 ? tex : vc) = a;
        }
        out.append(py::make_tuple(tex, vc));
    }
    return out;
}

AppearanceGrad appearance_buffers(const MeshList& meshes, const Appearance& a) {
    AppearanceGrad g;
    g.target.resize(2 * a.mesh.size());
    for (size_t m = 0; m < a.mesh.size(); ++m) {
        const MeshLook& l = a.mesh[m];
        if (l.grad_texture && l.textured()) g.target[2 * m].assign(static_cast<size_t>(l.tex_w) * l.tex_h * 3, 0.0);
        if (l.grad_vertex_color && !l.textured()) g.target[2 * m + 1].assign(meshes[m]->vertices().size(), 0.0);
    }
    return g;
}

bool wants_appearance_grad(const Appearance& a) {
    for (const MeshLook& l : a.mesh)
        if (l.grad_texture || l.grad_vertex_color) return true;
    return false;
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

// The hits of trace(): per view, with the meshes they refer to.
struct Records {
    MeshList meshes;
    std::vector<std::vector<HitRecord>> views;
    size_t size() const {
        size_t n = 0;
        for (const auto& v : views) n += v.size();
        return n;
    }
};

void check_meshes(const MeshList& meshes, const std::vector<ParamSet>& p) {
    if (p.empty()) throw std::invalid_argument("params: an empty batch");
    if (static_cast<size_t>(p[0].num_meshes) != meshes.size()) throw std::invalid_argument("params: mesh count mismatch");
}

// The pivots of a call that places meshes without Settings (intersect, first_hit_except): 3 a mesh.
std::vector<double> pivots_of(DArray pivots, int num_meshes) {
    const double* at = data_of(pivots, 3 * num_meshes, "pivots");
    return std::vector<double>(at, at + 3 * num_meshes);
}

void check_settings(const Settings& s, const std::vector<ParamSet>& p) {
    if (s.pivots.size() != 3 * static_cast<size_t>(p[0].num_meshes)) throw std::invalid_argument("settings: one pivot per mesh");
    if (s.light_kind.size() != static_cast<size_t>(p[0].num_lights)) throw std::invalid_argument("settings: one kind per light");
    if (p[0].num_views < 1) throw std::invalid_argument("params: no view");
}

py::array image_array(const std::vector<double>& img, std::vector<py::ssize_t> shape) {
    py::array_t<double> a(shape);
    std::copy(img.begin(), img.end(), a.mutable_data());
    return std::move(a);
}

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
        .def_property_readonly("num_open_edges", [](const MeshBVH& m) { return m.edges().open; },
                               "edges with one face: the open boundary of the welded surface")
        .def_property_readonly("welded_ids", [](const MeshBVH& m) {
            const std::vector<uint32_t>& w = m.edges().weld;
            py::array_t<int64_t> a(static_cast<py::ssize_t>(w.size()));
            std::copy(w.begin(), w.end(), a.mutable_data());
            return a;
        }, "the welded vertex id of every vertex")
        .def("contour_edges", [](const MeshBVH& m, DArray eye, bool point, bool prefilter) {
            // the contour edges as the boundary terms find them (through the float32 prefilter),
            // or by testing every edge (tests compare the two)
            const MeshEdges& E = m.edges();
            const Vec3 v = ParamSet::load_vec(data_of(eye, 3, "eye"));
            std::vector<int64_t> out;
            const size_t tested = for_each_contour(E, point ? v - E.centre : v, point,
                                                   [&](int64_t e, int) { out.push_back(e); }, prefilter);
            return py::make_tuple(out, tested);
        }, py::arg("eye"), py::arg("point") = true, py::arg("prefilter") = true,
           "contour edges seen from a point (rest frame) or along a direction, and how many edges were tested in double")
        .def_property_readonly("is_convex", [](const MeshBVH& m) { return m.edges().convex; },
                               "closed, connected and convex: cannot occlude or shadow itself")
        .def_property_readonly("is_planar", [](const MeshBVH& m) { return m.edges().planar; },
                               "all vertices in one plane: cannot occlude or shadow itself");
    m.def("live_bvh_count", &MeshBVH::live_count, "mesh BVHs alive in the process");
    m.def("device_alive", &Device::alive, "whether the shared Embree device exists");

    py::class_<Look>(m, "Look")
        .def(py::init([](py::object corner_uv, py::object corner_normal, py::object face_color, py::object vertex_color,
                         py::object texture, bool nearest, bool grad_texture, bool grad_vertex_color) {
                 Look l;
                 auto f = [](py::object o) { return o.is_none() ? o : py::object(FArray(o)); };
                 auto d = [](py::object o) { return o.is_none() ? o : py::object(DArray(o)); };
                 l.corner_uv = f(corner_uv);
                 l.corner_normal = f(corner_normal);
                 l.face_color = f(face_color);
                 l.vertex_color = d(vertex_color);
                 // float32 stays float32 (a mesh's own texture); anything else becomes float64
                 l.texture32 = !texture.is_none() && py::isinstance<py::array>(texture) &&
                               texture.cast<py::array>().dtype().is(py::dtype::of<float>());
                 l.texture = l.texture32 ? py::object(FArray(texture)) : d(texture);
                 l.nearest = nearest;
                 l.grad_texture = grad_texture;
                 l.grad_vertex_color = grad_vertex_color;
                 return l;
             }),
             py::arg("corner_uv") = py::none(), py::arg("corner_normal") = py::none(), py::arg("face_color") = py::none(),
             py::arg("vertex_color") = py::none(), py::arg("texture") = py::none(), py::arg("nearest") = false,
             py::arg("grad_texture") = false, py::arg("grad_vertex_color") = false);

    py::class_<Settings>(m, "Settings")
        .def(py::init([](int width, int height, int filter, int spp, uint64_t seed, std::vector<bool> channels,
                         std::vector<int> light_kinds, DArray pivots, std::vector<double> mesh_size,
                         double light_rmin_rel, double ray_eps_rel, double grazing_cos, int threads,
                         std::vector<uint8_t> mesh_grad, bool scene_grad, bool primary_edges, bool shadow_edges,
                         double edge_spp, std::vector<uint8_t> primary_meshes, std::vector<uint8_t> shadow_meshes,
                         std::vector<int> intersection_pairs, int sampler, double primary_guide_floor,
                         double edge_end_floor) {
                 Settings s;
                 s.width = width;
                 s.height = height;
                 s.filter = Filter::make(filter);
                 s.spp = spp;
                 if (sampler < 0 || sampler > 1) throw std::invalid_argument("sampler: 0 lattice, 1 mirrored");
                 s.pattern = static_cast<PixelPattern>(sampler);
                 s.seed = seed;
                 if (channels.size() != 6) throw std::invalid_argument("channels: (rgb, mask, depth, normal, uv, ids)");
                 s.channels = Channels::make(channels[0], channels[1], channels[2], channels[3], channels[4], channels[5]);
                 for (int k : light_kinds) {
                     if (k < 0 || k > 2) throw std::invalid_argument("light_kinds: 0 point, 1 directional, 2 ambient");
                     s.light_kind.push_back(static_cast<LightKind>(k));
                 }
                 s.pivots.assign(pivots.data(), pivots.data() + pivots.size());
                 s.light_rmin_rel = light_rmin_rel;
                 s.ray_eps_rel = ray_eps_rel;
                 s.grazing_cos = grazing_cos;
                 s.threads = threads;
                 s.primary_edges = primary_edges;
                 s.shadow_edges = shadow_edges;
                 s.edge_spp = edge_spp;
                 if (!(primary_guide_floor > 0 && primary_guide_floor <= 1))
                     throw std::invalid_argument("primary_guide_floor: in (0, 1]");
                 s.primary_guide_floor = primary_guide_floor;
                 if (!(edge_end_floor > 0 && edge_end_floor <= 1))
                     throw std::invalid_argument("edge_end_floor: in (0, 1]");
                 s.edge_end_floor = edge_end_floor;
                 s.scene_grad = scene_grad;
                 const size_t M = s.pivots.size() / 3;
                 for (const auto* mask : {&primary_meshes, &shadow_meshes, &mesh_grad})
                     if (!mask->empty() && mask->size() != M)
                         throw std::invalid_argument("primary_meshes / shadow_meshes / mesh_grad: one flag per mesh");
                 if (mesh_size.size() != M) throw std::invalid_argument("mesh_size: one value per mesh");
                 if (intersection_pairs.size() % 2) throw std::invalid_argument("intersection_pairs: pairs of mesh ids");
                 for (int i : intersection_pairs)
                     if (i < 0 || static_cast<size_t>(i) >= M) throw std::invalid_argument("intersection_pairs: bad mesh id");
                 s.mesh_size = std::move(mesh_size);
                 s.intersection_pairs = std::move(intersection_pairs);
                 s.primary_meshes = std::move(primary_meshes);
                 s.shadow_meshes = std::move(shadow_meshes);
                 s.mesh_grad = std::move(mesh_grad);
                 return s;
             }),
             py::arg("width"), py::arg("height"), py::arg("filter"), py::arg("spp"), py::arg("seed"),
             py::arg("channels"), py::arg("light_kinds"), py::arg("pivots"), py::arg("mesh_size"),
             py::arg("light_rmin_rel"), py::arg("ray_eps_rel"), py::arg("grazing_cos"), py::arg("threads"),
             py::arg("mesh_grad") = std::vector<uint8_t>{}, py::arg("scene_grad") = true,
             py::arg("primary_edges") = false, py::arg("shadow_edges") = false, py::arg("edge_spp") = 4.0,
             py::arg("primary_meshes") = std::vector<uint8_t>{}, py::arg("shadow_meshes") = std::vector<uint8_t>{},
             py::arg("intersection_pairs") = std::vector<int>{}, py::arg("sampler") = 0,
             py::arg("primary_guide_floor") = 0.25, py::arg("edge_end_floor") = 0.05)
        .def_property_readonly("band", [](const Settings& s) { return s.filter.band(); })
        .def_property_readonly("channels", [](const Settings& s) { return s.channels.count; });

    py::class_<Records>(m, "Records")
        .def("__len__", &Records::size)
        .def_property_readonly("views", [](const Records& r) { return r.views.size(); })
        .def_property_readonly("x_rest", [](const Records& r) {
            py::array_t<double> a({static_cast<py::ssize_t>(r.size()), py::ssize_t{3}});
            size_t i = 0;
            for (const auto& v : r.views)
                for (const HitRecord& h : v) {
                    for (int k = 0; k < 3; ++k) a.mutable_data()[3 * i + k] = h.x_rest[k];
                    ++i;
                }
            return a;
        })
        .def_property_readonly("mesh", [](const Records& r) {
            py::array_t<int32_t> a(static_cast<py::ssize_t>(r.size()));
            size_t i = 0;
            for (const auto& v : r.views)
                for (const HitRecord& h : v) a.mutable_data()[i++] = h.mesh;
            return a;
        })
        .def_property_readonly("bytes", [](const Records& r) { return r.size() * sizeof(HitRecord); });

    py::class_<SampleCache, std::shared_ptr<SampleCache>>(m, "SampleCache")
        .def_property_readonly("bytes", &SampleCache::bytes);

    // cache_bytes > 0: also return a SampleCache of the hits (up to that many bytes) for the backward
    // float32: the images come back as float32 (accumulated in float64 all the same)
    m.def("render_image", [](MeshList meshes, const Settings& s, const py::dict& params, const std::vector<Look>& looks,
                             size_t cache_bytes, bool float32) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(meshes, p);
        check_settings(s, p);
        const Appearance a = appearance_of(meshes, looks);
        const py::ssize_t B = static_cast<py::ssize_t>(p.size()), V = p[0].num_views;
        const std::vector<py::ssize_t> shape{B, V, s.height, s.width, s.channels.count};
        py::array img = float32 ? py::array(py::array_t<float>(shape)) : py::array(py::array_t<double>(shape));
        py::object ids = py::none();
        ImageOut out;
        if (float32) out.f32 = static_cast<float*>(img.mutable_data());
        else out.f64 = static_cast<double*>(img.mutable_data());
        if (s.channels.ids) {
            py::array_t<int32_t> id_arr(std::vector<py::ssize_t>{B, V, s.height, s.width, 2});
            out.ids = id_arr.mutable_data();
            ids = id_arr;
        }
        std::shared_ptr<SampleCache> cache;
        run_released([&](const Poll& poll) {
            Integrator integrator(meshes, s, p, a);
            // no more than its hits can fill: small renders then take little memory
            if (cache_bytes > 0)
                cache = std::make_shared<SampleCache>(integrator.num_tasks(), std::min(cache_bytes, integrator.max_hit_bytes()));
            integrator.image(poll, cache.get(), out);
            return 0;
        });
        const ImageSummary sum = float32 ? summarize(out.f32, s, p) : summarize(out.f64, s, p);
        return py::make_tuple(img, ids, cache, sum.finite, sum.background_only);
    }, py::arg("meshes"), py::arg("settings"), py::arg("params"), py::arg("looks"), py::arg("cache_bytes") = 0,
       py::arg("float32") = false);

    m.def("render_tangent", [](MeshList meshes, const Settings& s, const py::dict& params, const std::vector<Look>& looks,
                               const py::dict& tangents, py::object look_tangents, std::shared_ptr<SampleCache> cache) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(meshes, p);
        check_settings(s, p);
        const std::vector<ParamSet> d = params_from(tangents, 2, "tangents");
        const int B = static_cast<int>(p.size());
        if (d.size() % p.size()) throw std::invalid_argument("tangents: (K, B, ...) like params");
        const int K = static_cast<int>(d.size() / p.size());
        const Appearance a = appearance_of(meshes, looks);
        const LookTangents lt = look_tangents_of(look_tangents, meshes, a, K);
        const std::vector<double> img = run_released([&](const Poll& poll) {
            return Integrator(meshes, s, p, a).tangent(d, lt.pointers(), K, poll, cache.get());
        });
        return image_array(img, {K, B, p[0].num_views, s.height, s.width, s.channels.count});
    }, py::arg("meshes"), py::arg("settings"), py::arg("params"), py::arg("looks"), py::arg("tangents"),
       py::arg("look_tangents") = py::none(), py::arg("cache") = nullptr);

    m.def("render_gradient", [](MeshList meshes, const Settings& s, const py::dict& params, const std::vector<Look>& looks,
                                DArray grad_image, std::shared_ptr<SampleCache> cache) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(meshes, p);
        check_settings(s, p);
        const Appearance a = appearance_of(meshes, looks);
        const double* g = data_of(grad_image, static_cast<py::ssize_t>(p.size()) * p[0].num_views * s.width * s.height *
                                                  s.channels.count, "grad_image");
        AppearanceGrad agrad = appearance_buffers(meshes, a);
        const bool want = wants_appearance_grad(a);
        const std::vector<ParamSet> grads = run_released([&](const Poll& poll) {
            return Integrator(meshes, s, p, a).gradient(g, poll, cache.get(), want ? &agrad : nullptr);
        });
        return py::make_tuple(params_to_dict(grads), appearance_grads(agrad, meshes.size()));
    }, py::arg("meshes"), py::arg("settings"), py::arg("params"), py::arg("looks"), py::arg("grad_image"),
       py::arg("cache") = nullptr);

    m.def("trace_records", [](MeshList meshes, const Settings& s, const py::dict& params, const std::vector<Look>& looks) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(meshes, p);
        check_settings(s, p);
        if (p.size() != 1) throw std::invalid_argument("trace: one batch element");
        const Appearance a = appearance_of(meshes, looks);
        Records r;
        r.meshes = meshes;
        std::vector<std::vector<size_t>> band_start;
        r.views = run_released([&](const Poll& poll) { return Integrator(meshes, s, p, a).records(poll, band_start); });
        return r;
    });
    m.def("edge_counts", [](MeshList meshes, const Settings& s, const py::dict& params, const std::vector<Look>& looks) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(meshes, p);
        check_settings(s, p);
        const Appearance a = appearance_of(meshes, looks);
        const std::vector<EdgeCounts> cs =
            run_released([&](const Poll& poll) { return Integrator(meshes, s, p, a).edge_counts(poll); });
        py::list out;
        for (const EdgeCounts& c : cs) {
            py::dict d;
            d["primary_edges"] = c.primary_edges; d["primary_samples"] = c.primary_samples;
            d["primary_kept"] = c.primary_kept;
            d["intersection_segments"] = c.intersection_segments; d["intersection_samples"] = c.intersection_samples;
            d["intersection_kept"] = c.intersection_kept;
            d["shadow_edges"] = c.shadow_edges; d["shadow_samples"] = c.shadow_samples; d["shadow_kept"] = c.shadow_kept;
            out.append(d);
        }
        return out;
    });
    m.def("trace_rays_only", [](MeshList meshes, const Settings& s, const py::dict& params, const std::vector<Look>& looks) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(meshes, p);
        check_settings(s, p);
        const Appearance a = appearance_of(meshes, looks);
        return run_released([&](const Poll& poll) { return Integrator(meshes, s, p, a).rays_only(poll); });
    });
    m.def("intersect", [](MeshList meshes, const py::dict& params, DArray pivots, int threads, DArray origins,
                          DArray directions) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(meshes, p);
        const py::ssize_t n = origins.size() / 3;
        const double* o = data_of(origins, 3 * n, "origins");
        const double* d = data_of(directions, 3 * n, "directions");
        const std::vector<double> piv = pivots_of(pivots, p[0].num_meshes);
        RayHits hits = run_released([&](const Poll& poll) {
            TopLevel top(meshes, p[0], piv);
            return intersect_rays(top, o, d, n, threads, poll);
        });
        py::array_t<double> t(n), bary({n, py::ssize_t{2}});
        py::array_t<int32_t> mesh(n), face(n);
        std::copy(hits.t.begin(), hits.t.end(), t.mutable_data());
        std::copy(hits.bary.begin(), hits.bary.end(), bary.mutable_data());
        std::copy(hits.mesh.begin(), hits.mesh.end(), mesh.mutable_data());
        std::copy(hits.face.begin(), hits.face.end(), face.mutable_data());
        return py::make_tuple(t, mesh, face, bary);
    });
    // Tests: the boundary terms' single ray that passes by up to two faces of its own edge
    // (SkipFaces). skip: (k, 2) rows of (mesh, face), k <= 2. Returns (hit, mesh, face, t).
    m.def("first_hit_except", [](MeshList meshes, const py::dict& params, DArray pivots, DArray origin,
                                 DArray direction, double tnear, double tfar, py::array_t<int64_t> skip) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(meshes, p);
        const double* o = data_of(origin, 3, "origin");
        const double* d = data_of(direction, 3, "direction");
        const std::vector<double> piv = pivots_of(pivots, p[0].num_meshes);
        if (skip.ndim() != 2 || skip.shape(1) != 2 || skip.shape(0) > 2)
            throw std::invalid_argument("skip: expected (k, 2) rows of (mesh, face), k <= 2");
        SkipFaces faces;
        for (py::ssize_t k = 0; k < skip.shape(0); ++k) {
            faces.mesh[k] = static_cast<int>(skip.at(k, 0));
            faces.face[k] = skip.at(k, 1);
        }
        const TopLevel top(meshes, p[0], piv);
        const SingleHit h = first_hit_except(top, Vec3{o[0], o[1], o[2]}, Vec3{d[0], d[1], d[2]}, tnear, tfar, faces);
        return py::make_tuple(h.hit, static_cast<int64_t>(h.mesh), static_cast<int64_t>(h.face), h.t);
    });
    m.def("filter_profile", [](int kind, DArray s) {
        const Filter f = Filter::make(kind);
        py::array_t<double> w(s.size()), dw(s.size());
        for (py::ssize_t i = 0; i < s.size(); ++i) f.eval(s.data()[i], w.mutable_data()[i], dw.mutable_data()[i]);
        return py::make_tuple(w, dw, f.radius);
    });
    m.def("rodrigues", [](DArray w) {
        if (w.ndim() < 1 || w.shape(w.ndim() - 1) != 3) throw std::invalid_argument("w: expected shape (..., 3)");
        const py::ssize_t n = w.size() / 3;
        py::array_t<double> R({n, py::ssize_t{3}, py::ssize_t{3}}), J({n, py::ssize_t{3}, py::ssize_t{3}, py::ssize_t{3}});
        for (py::ssize_t i = 0; i < n; ++i) rodrigues(w.data() + 3 * i, R.mutable_data() + 9 * i, J.mutable_data() + 27 * i);
        return py::make_tuple(R, J);
    }, "rotation matrices (n, 3, 3) of axis-angle vectors (..., 3), and their Jacobians dR_ij/dw_k (n, 3, 3, 3)");
    m.def("fast_exp", [](DArray x) {
        py::array_t<double> out(x.size());
        for (py::ssize_t i = 0; i < x.size(); ++i) out.mutable_data()[i] = fast_exp(x.data()[i]);
        return out;
    }, "the splat's exp (tests compare it with numpy's)");
    m.def("light_term", [](int kind, DArray x, DArray n, DArray vec, double rmin) {
        if (kind < 0 || kind > 2) throw std::invalid_argument("kind: 0 point, 1 directional, 2 ambient");
        const LightTerm t = light_term(static_cast<LightKind>(kind), ParamSet::load_vec(data_of(x, 3, "x")),
                                       ParamSet::load_vec(data_of(n, 3, "n")), ParamSet::load_vec(data_of(vec, 3, "vec")),
                                       rmin);
        auto v = [](const Vec3& a) { return std::vector<double>{a.x, a.y, a.z}; };
        return py::make_tuple(t.g, v(t.dg_dx), v(t.dg_dn), v(t.dg_dvec));
    });
    m.def("shade_image", [](const Records& r, const Settings& s, const py::dict& params, const std::vector<Look>& looks) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(r.meshes, p);
        check_settings(s, p);
        const Appearance a = appearance_of(r.meshes, looks);
        const std::vector<double> img =
            run_released([&](const Poll& poll) { return shade_image(r.meshes, r.views, s, p[0], a, poll); });
        return image_array(img, {static_cast<py::ssize_t>(r.views.size()), s.height, s.width, s.channels.count});
    });
    m.def("shade_tangent", [](const Records& r, const Settings& s, const py::dict& params, const std::vector<Look>& looks,
                              const py::dict& tangents, py::object look_tangents) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(r.meshes, p);
        check_settings(s, p);
        const std::vector<ParamSet> d = params_from(tangents, 2, "tangents");
        const int K = static_cast<int>(d.size());
        const Appearance a = appearance_of(r.meshes, looks);
        const LookTangents lt = look_tangents_of(look_tangents, r.meshes, a, K);
        const std::vector<double> img = run_released(
            [&](const Poll& poll) { return shade_tangent(r.meshes, r.views, s, p[0], a, d, lt.pointers(), K, poll); });
        return image_array(img, {K, static_cast<py::ssize_t>(r.views.size()), s.height, s.width, s.channels.count});
    });
    m.def("shade_gradient", [](const Records& r, const Settings& s, const py::dict& params, const std::vector<Look>& looks,
                               DArray grad_image) {
        const std::vector<ParamSet> p = params_from(params, 1, "params");
        check_meshes(r.meshes, p);
        check_settings(s, p);
        const Appearance a = appearance_of(r.meshes, looks);
        const double* g = data_of(grad_image, static_cast<py::ssize_t>(r.views.size()) * s.width * s.height * s.channels.count,
                                  "grad_image");
        AppearanceGrad agrad = appearance_buffers(r.meshes, a);
        const bool want = wants_appearance_grad(a);
        const ParamSet grads = run_released([&](const Poll& poll) {
            return shade_gradient(r.meshes, r.views, s, p[0], a, g, poll, want ? &agrad : nullptr);
        });
        return py::make_tuple(params_to_dict({grads}), appearance_grads(agrad, r.meshes.size()));
    });
}
