#include "mesh_edges.h"

#include <algorithm>
#include <cmath>
#include <numeric>

#include "linalg.h"

namespace tigd {

namespace {
struct HalfEdge {
    uint32_t lo, hi;  // sorted vertex pair
    uint32_t face;
    bool forward;     // the face traverses lo -> hi
};

Vec3 vtx(const std::vector<double>& v, uint32_t i) { return {v[3 * i], v[3 * i + 1], v[3 * i + 2]}; }

int64_t find_root(std::vector<int64_t>& parent, int64_t i) {
    while (parent[i] != i) i = parent[i] = parent[parent[i]];
    return i;
}

// Sign of the opposite vertex of face g with respect to face f's plane: <= 0
// everywhere for an outward-oriented convex surface, >= 0 for an inward one.
double fold(const std::vector<double>& v, const std::vector<uint32_t>& faces, uint32_t f, uint32_t g) {
    const Vec3 a = vtx(v, faces[3 * f]), b = vtx(v, faces[3 * f + 1]), c = vtx(v, faces[3 * f + 2]);
    const Vec3 n = cross(b - a, c - a);
    double best = 0;  // the vertex of g farthest from f's plane (the two shared ones give ~0)
    for (int k = 0; k < 3; ++k) {
        const double d = dot(n, vtx(v, faces[3 * g + k]) - a);
        if (std::fabs(d) > std::fabs(best)) best = d;
    }
    return best;
}
bool is_planar(const std::vector<double>& v, const std::vector<uint32_t>& faces, double scale) {
    Vec3 n, a;  // plane of the largest face
    double best = 0;
    for (size_t f = 0; 3 * f < faces.size(); ++f) {
        const Vec3 p = vtx(v, faces[3 * f]);
        const Vec3 c = cross(vtx(v, faces[3 * f + 1]) - p, vtx(v, faces[3 * f + 2]) - p);
        if (length(c) > best) { best = length(c); n = c; a = p; }
    }
    if (!(best > 0)) return false;
    n = (1.0 / best) * n;
    for (size_t i = 0; 3 * i < v.size(); ++i)
        if (std::fabs(dot(n, vtx(v, static_cast<uint32_t>(i)) - a)) > 1e-9 * scale) return false;
    return true;
}
}  // namespace

MeshEdges build_mesh_edges(const std::vector<double>& vertices, const std::vector<uint32_t>& faces) {
    const size_t nf = faces.size() / 3;
    std::vector<HalfEdge> half;
    half.reserve(3 * nf);
    for (size_t f = 0; f < nf; ++f)
        for (int k = 0; k < 3; ++k) {
            const uint32_t a = faces[3 * f + k], b = faces[3 * f + (k + 1) % 3];
            if (a == b) continue;
            half.push_back({std::min(a, b), std::max(a, b), static_cast<uint32_t>(f), a < b});
        }
    std::sort(half.begin(), half.end(), [](const HalfEdge& x, const HalfEdge& y) {
        return x.lo != y.lo ? x.lo < y.lo : (x.hi != y.hi ? x.hi < y.hi : x.face < y.face);
    });
    MeshEdges out;
    out.face_normal.resize(3 * nf);
    for (size_t f = 0; f < nf; ++f) {
        const Vec3 a = vtx(vertices, faces[3 * f]);
        const Vec3 n = cross(vtx(vertices, faces[3 * f + 1]) - a, vtx(vertices, faces[3 * f + 2]) - a);
        for (int k = 0; k < 3; ++k) out.face_normal[3 * f + k] = n[k];
    }
    bool closed = nf > 0, oriented = true;
    std::vector<int64_t> parent(nf);
    std::iota(parent.begin(), parent.end(), 0);
    double scale = 0;
    for (double x : vertices) scale = std::max(scale, std::fabs(x));
    const double tol = 1e-9 * scale * scale * scale;  // fold() is a volume
    int convex_sign = 0;
    bool locally_convex = true;
    for (size_t i = 0; i < half.size();) {
        size_t j = i;
        while (j < half.size() && half[j].lo == half[i].lo && half[j].hi == half[i].hi) ++j;
        out.vertex.push_back(half[i].lo);
        out.vertex.push_back(half[i].hi);
        out.face.push_back(half[i].face);
        if (j - i == 1) {
            out.face.push_back(MeshEdges::kNone);
            closed = false;
        } else if (j - i == 2) {
            const uint32_t f = half[i].face, g = half[i + 1].face;
            out.face.push_back(g);
            if (half[i].forward == half[i + 1].forward) oriented = false;
            parent[find_root(parent, f)] = find_root(parent, g);
            const double d = fold(vertices, faces, f, g);
            const int sgn = d > tol ? 1 : (d < -tol ? -1 : 0);
            if (sgn != 0) {
                if (convex_sign == 0) convex_sign = sgn;
                else if (sgn != convex_sign) locally_convex = false;
            }
        } else {
            out.face.push_back(MeshEdges::kNonManifold);
            closed = false;
        }
        i = j;
    }
    int64_t components = 0;
    for (size_t f = 0; f < nf; ++f) components += find_root(parent, static_cast<int64_t>(f)) == static_cast<int64_t>(f);
    out.convex = closed && oriented && locally_convex && components == 1;
    out.planar = is_planar(vertices, faces, scale);
    return out;
}

}  // namespace tigd
