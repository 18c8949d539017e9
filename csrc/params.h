// The differentiable scene parameters (one layout for values, tangents and
// gradients) and the fixed render settings.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "camera.h"
#include "filter.h"
#include "linalg.h"

namespace tigd {

constexpr int kMaxLights = 64;  // visibility is one bit per light
// Shadow rays start this fraction of the hit's coordinates off the surface:
// more than the float32 rounding of the hit (hit_record.h: shadow_origin).
constexpr double kFloatOffset = 1e-5;

// World pose of mesh m: x_world = R_m (x_rest - pivot_m) + pivot_m + t_m.
// Camera pose (camera-to-world): x_world = cam_R x_cam + cam_t.
struct ParamSet {
    int num_meshes = 0, num_lights = 0;
    std::vector<double> R, t, albedo;        // M*9, M*3, M*3
    std::vector<double> light_pos, light_I;  // L*3, L*3
    double cam_R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    double cam_t[3] = {0, 0, 0};

    void resize(int m, int l) {
        num_meshes = m;
        num_lights = l;
        R.assign(9 * m, 0.0); t.assign(3 * m, 0.0); albedo.assign(3 * m, 0.0);
        light_pos.assign(3 * l, 0.0); light_I.assign(3 * l, 0.0);
        for (double& v : cam_R) v = 0;
        for (double& v : cam_t) v = 0;
    }
    Mat3 mesh_R(int m) const { return load_mat(&R[9 * m]); }
    Vec3 mesh_t(int m) const { return load_vec(&t[3 * m]); }
    Vec3 light_p(int l) const { return load_vec(&light_pos[3 * l]); }
    Mat3 camera_R() const { return load_mat(cam_R); }
    Vec3 camera_t() const { return load_vec(cam_t); }

    // Adds `o` into this (gradient reduction).
    void accumulate(const ParamSet& o) {
        add(R, o.R); add(t, o.t); add(albedo, o.albedo); add(light_pos, o.light_pos); add(light_I, o.light_I);
        for (int i = 0; i < 9; ++i) cam_R[i] += o.cam_R[i];
        for (int i = 0; i < 3; ++i) cam_t[i] += o.cam_t[i];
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

struct Settings {
    Intrinsics intr;
    Filter filter;
    int spp = 1;
    uint64_t seed = 0;
    double background[3] = {0, 0, 0};
    std::vector<double> pivots;  // M*3, not differentiated
    // Per mesh: its size (bounding-box diagonal). Offsets and clamps at a hit
    // scale with the mesh that was hit, so a huge floor does not coarsen a small object.
    std::vector<double> mesh_size;
    double light_rmin_rel = 1e-4;  // lower bound of the light distance (shading.h), per unit of size
    double ray_eps_rel = 1e-5;     // shadow-ray offset along the normal, per unit of size
    double grazing_cos = 1e-3;     // clamp of the area Jacobian's cosine (camera.h)
    int threads = 0;             // 0: all cores
    // Boundary terms (boundary_terms.h), computed by the backward and jvp only.
    bool primary_edges = false;  // occlusion boundaries seen from the camera
    bool shadow_edges = false;   // shadow boundaries of the point lights
    double edge_spp = 4;         // edge samples per pixel of (projected) edge length
    // Meshes whose contour edges each term samples (1 = yes), from the scene
    // analysis (torchigd/terms.py): a mesh that cannot hide or shadow anything
    // has none worth sampling. Empty: every mesh.
    std::vector<uint8_t> primary_meshes, shadow_meshes;
    // Mesh pairs (i, j), 2 ints a pair, whose intersection curves are sampled as occlusion boundaries.
    std::vector<int> intersection_pairs;
    static bool selected(const std::vector<uint8_t>& mask, int m) { return mask.empty() || mask[m] != 0; }
    double light_rmin(int m) const { return light_rmin_rel * mesh_size[m]; }
    double ray_eps(int m) const { return ray_eps_rel * mesh_size[m]; }
    // The largest shadow-ray offset (hit_record.h: shadow_origin) of a hit near x, on any mesh.
    double shadow_offset(const Vec3& x) const {
        double largest = 0;
        for (double size : mesh_size) largest = std::max(largest, ray_eps_rel * size);
        return largest + kFloatOffset * std::max({std::fabs(x.x), std::fabs(x.y), std::fabs(x.z)});
    }
};

// What the backward and shade() need of one traced sample that hit a mesh.
// Samples that hit nothing contribute (background - background) = 0 and are
// not recorded (the background is a control variate, see integrator.cpp).
struct HitRecord {
    Vec3 x_rest;       // hit point in the mesh's rest frame
    Vec3 n_rest;       // unit geometric normal, rest frame, facing the camera at trace time
    double logJ0 = 0;  // log area Jacobian at trace time (sample density)
    int32_t mesh = 0;
    uint64_t visible = 0;  // bit l: light l unoccluded at trace time
};

}  // namespace tigd
