// The differentiable scene parameters (one layout for values, tangents and
// gradients), the fixed render settings, and what a traced sample keeps.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "camera.h"
#include "filter.h"
#include "linalg.h"
#include "sampler.h"

namespace tigd {

constexpr int kMaxLights = 64;  // visibility is one bit per light
// Shadow rays start this fraction of the hit's coordinates off the surface:
// more than the float32 rounding of the hit (hit_record.h: shadow_origin).
constexpr double kFloatOffset = 1e-5;

enum class LightKind { Point = 0, Directional = 1, Ambient = 2 };

// One batch element's parameters. World pose of mesh m:
// x_world = R_m (x_rest - pivot_m) + pivot_m + t_m. View v's camera-to-world
// pose: x_world = cam_R_v x_cam + cam_t_v, intrinsics (fx, fy, cx, cy).
// light_vec is a point light's position or a directional light's direction
// of travel (unused by an ambient light).
struct ParamSet {
    int num_meshes = 0, num_lights = 0, num_views = 0;
    std::vector<double> R, t, albedo;         // M*9, M*3, M*3
    std::vector<double> light_vec, light_I;   // L*3, L*3
    std::vector<double> cam_R, cam_t, intr;   // V*9, V*3, V*4
    double background[3] = {0, 0, 0};         // radiance of rays that hit nothing

    void resize(int m, int l, int v) {
        num_meshes = m;
        num_lights = l;
        num_views = v;
        R.assign(9 * m, 0.0); t.assign(3 * m, 0.0); albedo.assign(3 * m, 0.0);
        light_vec.assign(3 * l, 0.0); light_I.assign(3 * l, 0.0);
        cam_R.assign(9 * v, 0.0); cam_t.assign(3 * v, 0.0); intr.assign(4 * v, 0.0);
        for (double& x : background) x = 0;
    }
    ParamSet zeros() const {
        ParamSet z;
        z.resize(num_meshes, num_lights, num_views);
        return z;
    }
    Mat3 mesh_R(int m) const { return load_mat(&R[9 * m]); }
    Vec3 mesh_t(int m) const { return load_vec(&t[3 * m]); }
    Vec3 light_v(int l) const { return load_vec(&light_vec[3 * l]); }
    Mat3 camera_R(int v) const { return load_mat(&cam_R[9 * v]); }
    Vec3 camera_t(int v) const { return load_vec(&cam_t[3 * v]); }
    Intrinsics intrinsics(int v, int width, int height) const {
        return Intrinsics{width, height, intr[4 * v], intr[4 * v + 1], intr[4 * v + 2], intr[4 * v + 3]};
    }

    // Adds `o` into this (gradient reduction).
    void accumulate(const ParamSet& o) {
        add(R, o.R); add(t, o.t); add(albedo, o.albedo); add(light_vec, o.light_vec); add(light_I, o.light_I);
        add(cam_R, o.cam_R); add(cam_t, o.cam_t); add(intr, o.intr);
        for (int i = 0; i < 3; ++i) background[i] += o.background[i];
    }

    static Mat3 load_mat(const double* p) {
        Mat3 a;
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) a.m[i][j] = p[3 * i + j];
        return a;
    }
    static Vec3 load_vec(const double* p) { return {p[0], p[1], p[2]}; }

  private:
    static void add(std::vector<double>& a, const std::vector<double>& b) {
        for (size_t i = 0; i < a.size(); ++i) a[i] += b[i];
    }
};

// Which images a render makes, as float channels per pixel (in this order:
// rgb, mask, depth, normal, uv; each present or not), plus the integer id images.
struct Channels {
    int count = 3;
    int rgb = 0, mask = -1, depth = -1, normal = -1, uv = -1;  // first channel of each, -1: not made
    bool ids = false;                                           // mesh_id / face_id of the nearest sample
    static constexpr int kMax = 10;
    static Channels make(bool rgb, bool mask, bool depth, bool normal, bool uv, bool ids) {
        Channels c;
        c.count = 0;
        auto take = [&](bool on, int n) { int first = on ? c.count : -1; c.count += on ? n : 0; return first; };
        c.rgb = take(rgb, 3);
        c.mask = take(mask, 1);
        c.depth = take(depth, 1);
        c.normal = take(normal, 3);
        c.uv = take(uv, 2);
        c.ids = ids;
        return c;
    }
};

struct Settings {
    int width = 0, height = 0;
    Filter filter;
    int spp = 1;
    PixelPattern pattern = PixelPattern::Lattice;  // where a pixel's samples lie (sampler.h)
    uint64_t seed = 0;
    Channels channels;
    std::vector<LightKind> light_kind;  // L
    std::vector<double> pivots;         // M*3, not differentiated
    // Per mesh: its size (bounding-box diagonal). Offsets and clamps at a hit
    // scale with the mesh that was hit, so a huge floor does not coarsen a small object.
    std::vector<double> mesh_size;
    double light_rmin_rel = 1e-4;  // lower bound of the light distance (shading.h), per unit of size
    double ray_eps_rel = 1e-6;     // shadow-ray offset along the normal, per unit of size
    double grazing_cos = 1e-3;     // clamp of the area Jacobian's cosine (camera.h)
    int threads = 0;               // 0: all cores
    // Per mesh: whether a gradient of its pose, albedo or appearance is wanted
    // (empty: every mesh). Samples on other meshes skip the backward work of
    // their own parameters (a static wall), unless the camera or a light is differentiated.
    std::vector<uint8_t> mesh_grad;
    bool scene_grad = true;  // camera, lights or background differentiated: every sample matters
    // Boundary terms (boundary_terms.h), computed by the backward and jvp only.
    bool primary_edges = false;  // occlusion boundaries seen from the camera
    bool shadow_edges = false;   // shadow boundaries of the point and directional lights
    double edge_spp = 4;         // edge samples per pixel of (projected) edge length
    // The share of its primary samples a silhouette edge keeps where the camera samples saw
    // nothing behind it (depth_guide.h); 1: no guide (it is then not built).
    double primary_guide_floor = 0.25;
    // The share of its samples a contour edge keeps where tries at its midpoint and near both
    // ends found nothing that counts (boundary_terms.cpp: a visible receiver of its shadow, or
    // a surface behind its silhouette); 1: no tries for either term, and 0.25 (the shadow
    // midpoint's own floor) none for shadows.
    double edge_end_floor = 0.05;
    // Meshes whose contour edges each term samples (1 = yes), from the scene
    // analysis (torchigd/terms.py): a mesh that cannot hide or shadow anything
    // has none worth sampling. Empty: every mesh.
    std::vector<uint8_t> primary_meshes, shadow_meshes;
    // Mesh pairs (i, j), 2 ints a pair, whose intersection curves are sampled as occlusion boundaries.
    std::vector<int> intersection_pairs;

    static bool selected(const std::vector<uint8_t>& mask, int m) { return mask.empty() || mask[m] != 0; }
    bool wants_grad(int m) const { return scene_grad || selected(mesh_grad, m); }
    double light_rmin(int m) const { return light_rmin_rel * mesh_size[m]; }
    double ray_eps(int m) const { return ray_eps_rel * mesh_size[m]; }
    // The largest shadow-ray offset (hit_record.h: shadow_origin) of a hit near x, on any mesh.
    double shadow_offset(const Vec3& x) const {
        double largest = 0;
        for (double size : mesh_size) largest = std::max(largest, ray_eps_rel * size);
        return largest + kFloatOffset * std::max({std::fabs(x.x), std::fabs(x.y), std::fabs(x.z)});
    }
};

// Rest-frame point x of mesh m placed by its pose: R (x - pivot) + pivot + t.
inline Vec3 world_point(const Settings& s, const ParamSet& p, int m, const Vec3& x) {
    const Vec3 pivot = ParamSet::load_vec(&s.pivots[3 * m]);
    return mul(p.mesh_R(m), x - pivot) + pivot + p.mesh_t(m);
}

// What the backward and shade() need of one traced sample that hit a mesh.
// Samples that hit nothing contribute (background - background) = 0 and are
// not recorded (the background is a control variate, see integrator.cpp).
struct HitRecord {
    Vec3 x_rest;       // hit point in the mesh's rest frame
    Vec3 n_rest;       // unit geometric normal, rest frame, facing the camera at trace time
    double logJ0 = 0;  // log area Jacobian at trace time (sample density)
    uint64_t visible = 0;  // bit l: light l unoccluded at trace time
    int32_t mesh = 0;
    uint32_t face = 0;
    float b1 = 0, b2 = 0;  // barycentrics on the face: uv, colours and smooth normals are looked up from them
};

}  // namespace tigd
