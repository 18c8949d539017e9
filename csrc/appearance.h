// What a mesh's surface looks like beyond one albedo: UV textures, vertex
// and face colours, smooth shading normals. A hit keeps its face and
// barycentrics, so every lookup is at fixed surface coordinates: their pose
// derivative is only the motion of the point (METHOD.md section 6). A mesh
// without a feature pays nothing for it (null arrays, one branch).
#pragma once
#include <cmath>
#include <cstdint>
#include <vector>

#include "linalg.h"

namespace tigd {

// Up to four texels and their weights: the texture's value at a uv is sum_k w_k T[index_k].
struct TexelTaps {
    int count = 0;
    uint32_t index[4];
    double w[4];
};

// Arrays owned by the Python Mesh (or params), valid for the duration of a call.
struct MeshLook {
    const float* corner_uv = nullptr;      // F*3*2: uv of each face corner (OpenGL convention, v up)
    const float* corner_normal = nullptr;  // F*3*3: unit shading normals of each face corner, rest frame
    const float* face_color = nullptr;     // F*3: linear RGB
    const double* vertex_color = nullptr;  // V*3: linear RGB, by the mesh's own vertex ids
    const double* texture = nullptr;       // tex_h*tex_w*3 linear RGB, row 0 at the top of the image
    const float* texture32 = nullptr;      // the same in float32 (a mesh's own texture: half the memory traffic)
    int tex_w = 0, tex_h = 0;
    bool nearest = false;                  // texel lookup: nearest instead of bilinear
    bool grad_texture = false, grad_vertex_color = false;  // gradients of those arrays are wanted
    bool smooth() const { return corner_normal != nullptr; }
    bool textured() const { return (texture != nullptr || texture32 != nullptr) && corner_uv != nullptr; }
    // out[ch] = sum_k w_k T[index_k][ch]: the texture's value at taps t (whichever precision it has:
    // one branch a lookup, not one a texel channel)
    void texel_sum(const TexelTaps& t, double out[3]) const {
        if (texture) {
            add_taps(t, texture, out);
        } else {
            add_taps(t, texture32, out);
        }
    }
    template <class T>
    static void add_taps(const TexelTaps& t, const T* tex, double out[3]) {
        for (int ch = 0; ch < 3; ++ch) out[ch] = 0;
        for (int k = 0; k < t.count; ++k) {
            const T* px = tex + 3 * static_cast<size_t>(t.index[k]);
            for (int ch = 0; ch < 3; ++ch) out[ch] += t.w[k] * static_cast<double>(px[ch]);
        }
    }
    const void* texel_address(size_t i) const {
        return texture ? static_cast<const void*>(texture + i) : static_cast<const void*>(texture32 + i);
    }
};

struct Appearance {
    std::vector<MeshLook> mesh;  // one per mesh (defaults: a plain albedo)
    const MeshLook& of(int m) const { return mesh[m]; }
    bool any_textured() const {
        for (const MeshLook& l : mesh)
            if (l.textured()) return true;
        return false;
    }
};

// OpenGL's GL_LINEAR (or GL_NEAREST) with GL_REPEAT: texel (i, j) (row i from
// the top) has its centre at ((j + 1/2) / W, 1 - (i + 1/2) / H). Always inlined: called once
// a textured hit, where GCC had made it a call (its struct returned through memory).
__attribute__((always_inline)) inline TexelTaps texel_taps(const MeshLook& look, double u, double v) {
    TexelTaps t;
    const int W = look.tex_w, H = look.tex_h;
    auto wrap = [](double x, int n) {
        if (x >= 0 && x < n) return static_cast<int>(x);  // inside the texture: no fmod (a libm call per tap)
        double f = std::fmod(x, static_cast<double>(n));
        if (f < 0) f += n;
        int i = static_cast<int>(f);
        return i >= n ? n - 1 : i;
    };
    if (!(std::fabs(u) < 1e9) || !(std::fabs(v) < 1e9)) return t;  // uv is checked in Python; guard the casts
    if (look.nearest) {
        const int j = wrap(std::floor(u * W), W), i = wrap(std::floor((1.0 - v) * H), H);
        t.count = 1;
        t.index[0] = static_cast<uint32_t>(i * W + j);
        t.w[0] = 1.0;
        return t;
    }
    const double x = u * W - 0.5, y = (1.0 - v) * H - 0.5;
    const double x0 = std::floor(x), y0 = std::floor(y), fx = x - x0, fy = y - y0;
    const int j0 = wrap(x0, W), j1 = wrap(x0 + 1, W), i0 = wrap(y0, H), i1 = wrap(y0 + 1, H);
    t.count = 4;
    t.index[0] = static_cast<uint32_t>(i0 * W + j0); t.w[0] = (1 - fx) * (1 - fy);
    t.index[1] = static_cast<uint32_t>(i0 * W + j1); t.w[1] = fx * (1 - fy);
    t.index[2] = static_cast<uint32_t>(i1 * W + j0); t.w[2] = (1 - fx) * fy;
    t.index[3] = static_cast<uint32_t>(i1 * W + j1); t.w[3] = fx * fy;
    return t;
}

// Barycentric interpolation of per-corner data (k values per corner) of face f.
template <class T>
inline void corner_lerp(const T* data, int k, uint32_t f, double b1, double b2, double* out) {
    const T* c = data + static_cast<size_t>(f) * 3 * k;
    const double b0 = 1.0 - b1 - b2;
    for (int i = 0; i < k; ++i) out[i] = b0 * c[i] + b1 * c[k + i] + b2 * c[2 * k + i];
}

// Starts loading the texels of taps `t`: a large texture's texels are cache
// misses, and tracing the hit's shadow rays first gives them time to arrive
// (no effect on any value).
inline void prefetch_texels(const MeshLook& look, const TexelTaps& t) {
    for (int k = 0; k < t.count; ++k) __builtin_prefetch(look.texel_address(3 * static_cast<size_t>(t.index[k])));
}
inline void prefetch_texels(const MeshLook& look, uint32_t f, float b1, float b2) {
    double uv[2];
    corner_lerp(look.corner_uv, 2, f, b1, b2, uv);
    prefetch_texels(look, texel_taps(look, uv[0], uv[1]));
}

// Hanika's shadow-terminator offset ("Hacking the shadow terminator", 2021):
// the point where a smooth-shaded face's shadow ray starts, moved off the flat
// face toward the curved surface its vertex normals describe (never inward).
// `p` and the corners `v[3]` in the rest frame.
inline Vec3 terminator_point(const Vec3& p, const Vec3 v[3], const float* corner_normal, uint32_t f, double b1,
                             double b2, const Vec3& n_geom) {
    const float* cn = corner_normal + static_cast<size_t>(f) * 9;
    const double b[3] = {1.0 - b1 - b2, b1, b2};
    Vec3 q;
    for (int k = 0; k < 3; ++k) {
        const Vec3 n{cn[3 * k], cn[3 * k + 1], cn[3 * k + 2]};
        const Vec3 proj = p - dot(p - v[k], n) * n;  // p on the tangent plane of corner k
        q += b[k] * proj;
    }
    return dot(q - p, n_geom) > 0 ? q : p;
}

// The derivative of terminator_point along a direction `dp` in the face's plane (same arguments):
// q = p - sum_k b_k h_k n_k, h_k = (p - v_k).n_k, so dq = dp - sum_k (db_k h_k + b_k n_k.dp) n_k,
// with db_k from the barycentrics' gradients on the face. The rendered shadow edge on a smooth
// mesh is where these points meet the shadow boundary, and this maps its motion (boundary_terms).
inline Vec3 terminator_point_derivative(const Vec3& p, const Vec3 v[3], const float* corner_normal, uint32_t f,
                                        double b1, double b2, const Vec3& n_geom, const Vec3& dp) {
    const float* cn = corner_normal + static_cast<size_t>(f) * 9;
    const double b[3] = {1.0 - b1 - b2, b1, b2};
    const Vec3 e1 = v[1] - v[0], e2 = v[2] - v[0], N = cross(e1, e2);
    const double NN = dot(N, N);
    if (!(NN > 0)) return dp;
    double db[3];
    db[1] = dot(cross(e2, N), dp) / NN;
    db[2] = dot(cross(N, e1), dp) / NN;
    db[0] = -db[1] - db[2];
    if (!(dot(terminator_point(p, v, corner_normal, f, b1, b2, n_geom) - p, n_geom) > 0)) return dp;  // q = p there
    Vec3 dq = dp;
    for (int k = 0; k < 3; ++k) {
        const Vec3 n{cn[3 * k], cn[3 * k + 1], cn[3 * k + 2]};
        dq = dq - (db[k] * dot(p - v[k], n) + b[k] * dot(n, dp)) * n;
    }
    return dq;
}

}  // namespace tigd
