#include "intersections.h"

#include <algorithm>
#include <array>
#include <cmath>

namespace tigd {

namespace {
struct Tri {
    Vec3 v[3];
    Vec3 lo, hi;
    uint32_t face;
};

bool boxes_overlap(const Vec3& alo, const Vec3& ahi, const Vec3& blo, const Vec3& bhi) {
    for (int k = 0; k < 3; ++k)
        if (ahi[k] < blo[k] || bhi[k] < alo[k]) return false;
    return true;
}

// The triangles of mesh m (world frame) whose boxes meet [lo, hi].
std::vector<Tri> triangles_in(const MeshBVH& mesh, const Settings& s, const ParamSet& p, int m, const Vec3& lo,
                              const Vec3& hi) {
    std::vector<Tri> out;
    for (int64_t f = 0; f < mesh.num_faces(); ++f) {
        const uint32_t* fv = mesh.face(static_cast<uint32_t>(f));
        Tri t;
        t.face = static_cast<uint32_t>(f);
        for (int k = 0; k < 3; ++k) t.v[k] = world_point(s, p, m, mesh.vertex(fv[k]));
        for (int k = 0; k < 3; ++k) {
            t.lo[k] = std::min({t.v[0][k], t.v[1][k], t.v[2][k]});
            t.hi[k] = std::max({t.v[0][k], t.v[1][k], t.v[2][k]});
        }
        if (boxes_overlap(t.lo, t.hi, lo, hi)) out.push_back(t);
    }
    return out;
}

// The part of triangle t on the plane (n, point o): false when it does not
// cross it along a segment. Returns the two crossing points.
bool cross_plane(const Tri& t, const Vec3& n, const Vec3& o, Vec3& a, Vec3& b) {
    double s[3];
    for (int k = 0; k < 3; ++k) s[k] = dot(n, t.v[k] - o);
    if ((s[0] > 0 && s[1] > 0 && s[2] > 0) || (s[0] < 0 && s[1] < 0 && s[2] < 0)) return false;
    if (s[0] == 0 && s[1] == 0 && s[2] == 0) return false;  // coplanar: no curve
    Vec3 pts[3];
    int n_pts = 0;
    for (int k = 0; k < 3 && n_pts < 3; ++k) {
        const int j = (k + 1) % 3;
        if (s[k] == 0) pts[n_pts++] = t.v[k];
        if (n_pts < 3 && s[k] * s[j] < 0) pts[n_pts++] = t.v[k] + (s[k] / (s[k] - s[j])) * (t.v[j] - t.v[k]);
    }
    if (n_pts < 2) return false;
    a = pts[0];
    b = pts[1];
    return true;
}

// Segment of T1 and T2 in general position (none when they only touch).
bool triangle_intersection(const Tri& t1, const Tri& t2, Vec3& a, Vec3& b) {
    const Vec3 n1 = cross(t1.v[1] - t1.v[0], t1.v[2] - t1.v[0]), n2 = cross(t2.v[1] - t2.v[0], t2.v[2] - t2.v[0]);
    Vec3 p0, p1, q0, q1;
    if (!cross_plane(t1, n2, t2.v[0], p0, p1) || !cross_plane(t2, n1, t1.v[0], q0, q1)) return false;
    const Vec3 d = cross(n1, n2);
    if (!(dot(d, d) > 0)) return false;
    double tp0 = dot(d, p0), tp1 = dot(d, p1), tq0 = dot(d, q0), tq1 = dot(d, q1);
    if (tp0 > tp1) { std::swap(tp0, tp1); std::swap(p0, p1); }
    if (tq0 > tq1) { std::swap(tq0, tq1); std::swap(q0, q1); }
    const double lo = std::max(tp0, tq0), hi = std::min(tp1, tq1);
    if (!(hi > lo)) return false;
    a = tp0 >= tq0 ? p0 : q0;
    b = tp1 <= tq1 ? p1 : q1;
    return true;
}
}  // namespace

void world_bounds(const MeshBVH& mesh, const Settings& s, const ParamSet& p, int m, Vec3& lo, Vec3& hi) {
    lo = Vec3{INFINITY, INFINITY, INFINITY};
    hi = Vec3{-INFINITY, -INFINITY, -INFINITY};
    const std::vector<double>& v = mesh.vertices();
    for (size_t i = 0; 3 * i < v.size(); ++i) {
        const Vec3 w = world_point(s, p, m, Vec3{v[3 * i], v[3 * i + 1], v[3 * i + 2]});
        for (int k = 0; k < 3; ++k) { lo[k] = std::min(lo[k], w[k]); hi[k] = std::max(hi[k], w[k]); }
    }
}

std::vector<IntersectionSegment> intersection_segments(const TopLevel& top, const Settings& s, const ParamSet& p,
                                                       const std::vector<int>& pairs) {
    std::vector<IntersectionSegment> out;
    for (size_t k = 0; k + 1 < pairs.size(); k += 2) {
        const int ma = pairs[k], mb = pairs[k + 1];
        Vec3 alo, ahi, blo, bhi;
        world_bounds(top.mesh(ma), s, p, ma, alo, ahi);
        world_bounds(top.mesh(mb), s, p, mb, blo, bhi);
        if (!boxes_overlap(alo, ahi, blo, bhi)) continue;
        Vec3 lo, hi;
        for (int c = 0; c < 3; ++c) {
            const double pad = 1e-9 * (std::fabs(alo[c]) + std::fabs(ahi[c]) + std::fabs(blo[c]) + std::fabs(bhi[c]));
            lo[c] = std::max(alo[c], blo[c]) - pad;
            hi[c] = std::min(ahi[c], bhi[c]) + pad;
        }
        const std::vector<Tri> A = triangles_in(top.mesh(ma), s, p, ma, lo, hi);
        const std::vector<Tri> B = triangles_in(top.mesh(mb), s, p, mb, lo, hi);
        if (A.empty() || B.empty()) continue;
        // a uniform grid over the overlap holding B's triangles
        const int n = std::max(1, std::min(64, static_cast<int>(std::cbrt(static_cast<double>(B.size())))));
        auto cell_range = [&](const Tri& t, int c, int& i0, int& i1) {
            const double w = hi[c] - lo[c];
            if (!(w > 0)) { i0 = i1 = 0; return; }
            i0 = std::clamp(static_cast<int>(std::floor((t.lo[c] - lo[c]) / w * n)), 0, n - 1);
            i1 = std::clamp(static_cast<int>(std::floor((t.hi[c] - lo[c]) / w * n)), 0, n - 1);
        };
        std::vector<std::vector<uint32_t>> grid(static_cast<size_t>(n) * n * n);
        for (size_t j = 0; j < B.size(); ++j) {
            int r[3][2];
            for (int c = 0; c < 3; ++c) cell_range(B[j], c, r[c][0], r[c][1]);
            for (int x = r[0][0]; x <= r[0][1]; ++x)
                for (int y = r[1][0]; y <= r[1][1]; ++y)
                    for (int z = r[2][0]; z <= r[2][1]; ++z) grid[(static_cast<size_t>(x) * n + y) * n + z].push_back(j);
        }
        std::vector<int64_t> stamp(B.size(), -1);  // B triangles already tested against the current A triangle
        for (size_t i = 0; i < A.size(); ++i) {
            int r[3][2];
            for (int c = 0; c < 3; ++c) cell_range(A[i], c, r[c][0], r[c][1]);
            for (int x = r[0][0]; x <= r[0][1]; ++x)
                for (int y = r[1][0]; y <= r[1][1]; ++y)
                    for (int z = r[2][0]; z <= r[2][1]; ++z)
                        for (uint32_t j : grid[(static_cast<size_t>(x) * n + y) * n + z]) {
                            if (stamp[j] == static_cast<int64_t>(i)) continue;
                            stamp[j] = static_cast<int64_t>(i);
                            if (!boxes_overlap(A[i].lo, A[i].hi, B[j].lo, B[j].hi)) continue;
                            IntersectionSegment seg;
                            if (!triangle_intersection(A[i], B[j], seg.a, seg.b)) continue;
                            seg.mesh[0] = ma;
                            seg.mesh[1] = mb;
                            seg.face[0] = A[i].face;
                            seg.face[1] = B[j].face;
                            out.push_back(seg);
                        }
        }
    }
    return out;
}

}  // namespace tigd
