#include "mesh_edges.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <numeric>
#include <unordered_map>

namespace tigd {

namespace {
// Vertices closer than this fraction of their shortest incident edge are one
// vertex: float round-off of a file's duplicated positions, never a feature.
constexpr double kWeldRel = 1e-5;
// A fold whose opposite vertex lies within this sine of the face's plane is
// flat; larger folds decide convexity (a relative, scale-free measure).
constexpr double kFlatSine = 1e-7;
// Planar: every vertex within this fraction of the mesh's size of one plane.
constexpr double kPlanarRel = 1e-6;

struct UnionFind {
    std::vector<int64_t> parent;
    explicit UnionFind(size_t n) : parent(n) { std::iota(parent.begin(), parent.end(), 0); }
    int64_t find(int64_t i) {
        while (parent[i] != i) i = parent[i] = parent[parent[i]];
        return i;
    }
    void join(int64_t a, int64_t b) {  // the smaller index stays the root: deterministic representatives
        a = find(a);
        b = find(b);
        if (a != b) parent[std::max(a, b)] = std::min(a, b);
    }
};

Vec3 vtx(const std::vector<double>& v, uint32_t i) { return {v[3 * i], v[3 * i + 1], v[3 * i + 2]}; }

// weld[i]: the welded id of input vertex i (dense ids in order of first appearance).
std::vector<uint32_t> weld_vertices(const std::vector<double>& v, const std::vector<uint32_t>& faces,
                                    std::vector<Vec3>& points) {
    const size_t nv = v.size() / 3, nf = faces.size() / 3;
    std::vector<double> tol(nv, 0.0);  // 0 for a vertex no face uses: only exact duplicates weld to it
    std::vector<double> shortest(nv, INFINITY);
    for (size_t f = 0; f < nf; ++f)
        for (int k = 0; k < 3; ++k) {
            const uint32_t a = faces[3 * f + k], b = faces[3 * f + (k + 1) % 3];
            const double l = length(vtx(v, a) - vtx(v, b));
            if (l > 0) {
                shortest[a] = std::min(shortest[a], l);
                shortest[b] = std::min(shortest[b], l);
            }
        }
    double cell = 0;
    for (size_t i = 0; i < nv; ++i) {
        if (std::isfinite(shortest[i])) tol[i] = kWeldRel * shortest[i];
        cell = std::max(cell, tol[i]);
    }
    UnionFind uf(nv);
    if (!(cell > 0)) cell = 1.0;  // nothing but exact duplicates can weld
    struct KeyHash {
        size_t operator()(const std::array<int64_t, 3>& k) const {
            return static_cast<size_t>(k[0] * 73856093LL ^ k[1] * 19349663LL ^ k[2] * 83492791LL);
        }
    };
    std::unordered_map<std::array<int64_t, 3>, std::vector<uint32_t>, KeyHash> grid;
    grid.reserve(nv);
    auto key_of = [&](const Vec3& p) {
        return std::array<int64_t, 3>{static_cast<int64_t>(std::floor(p.x / cell)),
                                      static_cast<int64_t>(std::floor(p.y / cell)),
                                      static_cast<int64_t>(std::floor(p.z / cell))};
    };
    for (size_t i = 0; i < nv; ++i) {
        const Vec3 p = vtx(v, static_cast<uint32_t>(i));
        const std::array<int64_t, 3> k = key_of(p);
        for (int64_t dx = -1; dx <= 1; ++dx)
            for (int64_t dy = -1; dy <= 1; ++dy)
                for (int64_t dz = -1; dz <= 1; ++dz) {
                    auto it = grid.find({k[0] + dx, k[1] + dy, k[2] + dz});
                    if (it == grid.end()) continue;
                    for (uint32_t j : it->second) {
                        const Vec3 q = vtx(v, j);
                        const double d = length(p - q);
                        if (d == 0 || d <= std::min(tol[i], tol[j])) uf.join(static_cast<int64_t>(i), j);
                    }
                }
        grid[k].push_back(static_cast<uint32_t>(i));
    }
    std::vector<uint32_t> weld(nv);
    std::vector<int64_t> dense(nv, -1);
    for (size_t i = 0; i < nv; ++i) {
        const int64_t r = uf.find(static_cast<int64_t>(i));
        if (dense[r] < 0) {
            dense[r] = static_cast<int64_t>(points.size());
            points.push_back(vtx(v, static_cast<uint32_t>(r)));
        }
        weld[i] = static_cast<uint32_t>(dense[r]);
    }
    return weld;
}

struct HalfEdge {
    uint32_t lo, hi;   // welded end points, sorted
    uint32_t face;     // input face id
    uint32_t opposite; // welded vertex of the face opposite the edge
    bool forward;      // the face (as written) traverses lo -> hi
};

bool is_planar(const std::vector<Vec3>& pts, const std::vector<std::array<uint32_t, 3>>& tris, const Vec3& centre,
               double size) {
    Vec3 n;
    double best = 0;
    for (const auto& t : tris) {
        const Vec3 c = cross(pts[t[1]] - pts[t[0]], pts[t[2]] - pts[t[0]]);
        if (length(c) > best) { best = length(c); n = c; }
    }
    if (!(best > 0)) return false;
    n = (1.0 / best) * n;
    const Vec3 a = pts[tris[0][0]] - centre;
    for (const Vec3& p : pts)
        if (std::fabs(dot(n, (p - centre) - a)) > kPlanarRel * size) return false;
    return true;
}
}  // namespace

MeshEdges build_mesh_edges(const std::vector<double>& vertices, const std::vector<uint32_t>& faces) {
    MeshEdges out;
    out.weld = weld_vertices(vertices, faces, out.point);
    // Everything below works in coordinates centred on the mesh, so that no
    // tolerance depends on where the mesh sits in the world.
    Vec3 lo{INFINITY, INFINITY, INFINITY}, hi{-INFINITY, -INFINITY, -INFINITY};
    for (const Vec3& p : out.point)
        for (int k = 0; k < 3; ++k) { lo[k] = std::min(lo[k], p[k]); hi[k] = std::max(hi[k], p[k]); }
    const Vec3 centre = 0.5 * (lo + hi);
    out.size = out.point.empty() ? 0.0 : length(hi - lo);
    out.centre = out.point.empty() ? Vec3{} : centre;

    // welded triangles, each geometric triangle once
    const size_t nf = faces.size() / 3;
    std::vector<std::array<uint32_t, 3>> tris;
    std::vector<uint32_t> tri_face;
    {
        std::vector<std::pair<std::array<uint32_t, 3>, uint32_t>> keyed;
        keyed.reserve(nf);
        for (size_t f = 0; f < nf; ++f) {
            std::array<uint32_t, 3> w{out.weld[faces[3 * f]], out.weld[faces[3 * f + 1]], out.weld[faces[3 * f + 2]]};
            if (w[0] == w[1] || w[1] == w[2] || w[0] == w[2]) continue;  // collapsed by welding: no area
            std::array<uint32_t, 3> key = w;
            std::sort(key.begin(), key.end());
            keyed.push_back({key, static_cast<uint32_t>(f)});
        }
        std::stable_sort(keyed.begin(), keyed.end(),
                         [](const auto& a, const auto& b) { return a.first < b.first; });
        for (size_t i = 0; i < keyed.size(); ++i) {
            if (i > 0 && keyed[i].first == keyed[i - 1].first) continue;  // a duplicate sheet
            const uint32_t f = keyed[i].second;
            tris.push_back({out.weld[faces[3 * f]], out.weld[faces[3 * f + 1]], out.weld[faces[3 * f + 2]]});
            tri_face.push_back(f);
        }
        // back to face order, so that edges come out in a stable order
        std::vector<size_t> order(tris.size());
        std::iota(order.begin(), order.end(), 0);
        std::sort(order.begin(), order.end(), [&](size_t a, size_t b) { return tri_face[a] < tri_face[b]; });
        std::vector<std::array<uint32_t, 3>> t2;
        std::vector<uint32_t> f2;
        for (size_t i : order) { t2.push_back(tris[i]); f2.push_back(tri_face[i]); }
        tris.swap(t2);
        tri_face.swap(f2);
    }
    out.planar = !tris.empty() && is_planar(out.point, tris, centre, out.size);

    std::vector<HalfEdge> half;
    half.reserve(3 * tris.size());
    for (size_t t = 0; t < tris.size(); ++t)
        for (int k = 0; k < 3; ++k) {
            const uint32_t a = tris[t][k], b = tris[t][(k + 1) % 3], c = tris[t][(k + 2) % 3];
            half.push_back({std::min(a, b), std::max(a, b), static_cast<uint32_t>(t), c, a < b});
        }
    std::sort(half.begin(), half.end(), [](const HalfEdge& x, const HalfEdge& y) {
        return x.lo != y.lo ? x.lo < y.lo : (x.hi != y.hi ? x.hi < y.hi : x.face < y.face);
    });

    // edges, and the face graph for orientation and connectivity
    std::vector<std::array<int64_t, 2>> links;  // pairs of triangles sharing a manifold edge
    std::vector<char> same_direction;           // whether they traverse it the same way
    bool closed = !tris.empty();
    UnionFind components(tris.size());
    for (size_t i = 0; i < half.size();) {
        size_t j = i;
        while (j < half.size() && half[j].lo == half[i].lo && half[j].hi == half[i].hi) ++j;
        for (size_t k = i + 1; k < j; ++k) components.join(half[i].face, half[k].face);
        if (j - i > 2) {
            ++out.non_manifold;
            closed = false;
        } else {
            out.vertex.push_back(half[i].lo);
            out.vertex.push_back(half[i].hi);
            out.face.push_back(tri_face[half[i].face]);
            out.opposite.push_back(half[i].opposite);
            if (j - i == 1) {
                ++out.open;
                out.face.push_back(MeshEdges::kNone);
                out.opposite.push_back(half[i].opposite);
                closed = false;
            } else {
                out.face.push_back(tri_face[half[i + 1].face]);
                out.opposite.push_back(half[i + 1].opposite);
                links.push_back({half[i].face, half[i + 1].face});
                same_direction.push_back(half[i].forward == half[i + 1].forward);
            }
        }
        i = j;
    }
    out.planes.resize(out.vertex.size() / 2);
    for (int64_t e = 0; e < out.size_edges(); ++e) {
        const Vec3 a = out.end(e, 0), ab = out.end(e, 1) - a;
        for (int k = 0; k < 2; ++k) {
            out.planes[e].n[k] = cross(ab, out.opposite_point(e, k) - a);
            out.planes[e].offset[k] = dot(out.planes[e].n[k], a - centre);
        }
    }
    out.half_extent = out.point.empty() ? 0.0 : 0.5 * std::max({hi.x - lo.x, hi.y - lo.y, hi.z - lo.z});
    {
        MeshEdges::Planes32& q = out.planes32;
        const size_t ne = out.planes.size();
        for (int c = 0; c < 3; ++c) {
            q.n0[c].assign(ne, 0.0f);
            q.n1[c].assign(ne, 0.0f);
        }
        q.offset0.assign(ne, 0.0f);
        q.offset1.assign(ne, 0.0f);
        // (an open edge's second plane repeats its first, see `opposite`: its sides agree, so
        // it is always a candidate, as it is always a contour)
        for (size_t e = 0; e < ne; ++e) {
            for (int k = 0; k < 2; ++k) {
                const Vec3& n = out.planes[e].n[k];
                const double norm1 = std::fabs(n.x) + std::fabs(n.y) + std::fabs(n.z);
                if (!(norm1 > 0) || !std::isfinite(norm1)) continue;  // a degenerate face: left zero
                for (int c = 0; c < 3; ++c) (k ? q.n1 : q.n0)[c][e] = static_cast<float>(n[c] / norm1);
                (k ? q.offset1 : q.offset0)[e] = static_cast<float>(out.planes[e].offset[k] / norm1);
            }
        }
    }
    int64_t count = 0;
    for (size_t t = 0; t < tris.size(); ++t) count += components.find(static_cast<int64_t>(t)) == static_cast<int64_t>(t);
    if (!closed || count != 1) return out;  // open, non-manifold or in pieces: can hide itself

    // Orient the faces consistently (breadth-first over the manifold edges),
    // whatever the file's winding; a conflict means a non-orientable surface.
    std::vector<std::vector<std::pair<int64_t, bool>>> adj(tris.size());
    for (size_t k = 0; k < links.size(); ++k) {
        adj[links[k][0]].push_back({links[k][1], same_direction[k] != 0});
        adj[links[k][1]].push_back({links[k][0], same_direction[k] != 0});
    }
    std::vector<int> flip(tris.size(), -1);
    std::vector<int64_t> queue{0};
    flip[0] = 0;
    for (size_t q = 0; q < queue.size(); ++q) {
        const int64_t t = queue[q];
        for (const auto& [u, same] : adj[t]) {
            const int want = same ? 1 - flip[t] : flip[t];  // traversing it the same way: one of them is flipped
            if (flip[u] < 0) {
                flip[u] = want;
                queue.push_back(u);
            } else if (flip[u] != want) {
                return out;  // non-orientable
            }
        }
    }
    // Locally convex: every fold bends the same way, measured as a sine (scale-free).
    int sign = 0;
    for (size_t k = 0; k < links.size(); ++k) {
        const auto& f = tris[links[k][0]];
        const Vec3 a = out.point[f[0]] - centre;
        Vec3 n = cross(out.point[f[1]] - out.point[f[0]], out.point[f[2]] - out.point[f[0]]);
        if (flip[links[k][0]]) n = -n;
        const double nl = length(n);
        if (!(nl > 0)) continue;
        const auto& g = tris[links[k][1]];
        double best = 0;  // the vertex of g off f's plane (the shared two give ~0)
        for (int c = 0; c < 3; ++c) {
            const Vec3 d = (out.point[g[c]] - centre) - a;
            const double dl = length(d);
            if (!(dl > 0)) continue;
            const double s = dot(n, d) / (nl * dl);
            if (std::fabs(s) > std::fabs(best)) best = s;
        }
        const int sg = best > kFlatSine ? 1 : (best < -kFlatSine ? -1 : 0);
        if (sg == 0) continue;
        if (sign == 0) sign = sg;
        else if (sg != sign) return out;
    }
    out.convex = true;
    return out;
}

void contour_candidates(const MeshEdges& E, const Vec3& eye, bool point, std::vector<int64_t>& out) {
    // The scaled sides s_k = offset_k - n_k . eye (point) or n_k . eye (direction) have |n_k|_1 = 1
    // and |offset_k| <= half_extent, so float32 computes them within 8 * 2^-24 (half_extent +
    // |eye|_inf) of the double test's values: beyond `bound` their signs are the double test's.
    const double eye_inf = std::max({std::fabs(eye.x), std::fabs(eye.y), std::fabs(eye.z)});
    const float bound = static_cast<float>(1e-6 * ((point ? E.half_extent : 0.0) + eye_inf));
    const float ex = static_cast<float>(eye.x), ey = static_cast<float>(eye.y), ez = static_cast<float>(eye.z);
    const float with_offset = point ? 1.0f : 0.0f;  // a direction's sides are -s: the same test
    const MeshEdges::Planes32& q = E.planes32;
    const float *a0 = q.n0[0].data(), *a1 = q.n0[1].data(), *a2 = q.n0[2].data(), *o0 = q.offset0.data();
    const float *b0 = q.n1[0].data(), *b1 = q.n1[1].data(), *b2 = q.n1[2].data(), *o1 = q.offset1.data();
    constexpr int64_t kChunk = 1024;
    int8_t maybe[kChunk];  // a candidate unless both sides are clear of rounding and opposite
    const int64_t n = E.size_edges();
    for (int64_t e0 = 0; e0 < n; e0 += kChunk) {
        const int64_t m = std::min(kChunk, n - e0);
        for (int64_t i = 0; i < m; ++i) {
            const int64_t e = e0 + i;
            const float s0 = with_offset * o0[e] - (a0[e] * ex + a1[e] * ey + a2[e] * ez);
            const float s1 = with_offset * o1[e] - (b0[e] * ex + b1[e] * ey + b2[e] * ez);
            // (a product that underflows to 0 only keeps an edge: the double test decides it)
            maybe[i] = static_cast<int8_t>((std::fabs(s0) <= bound) | (std::fabs(s1) <= bound) | (s0 * s1 >= 0.0f));
        }
        for (int64_t i = 0; i < m; ++i)
            if (maybe[i]) out.push_back(e0 + i);
    }
}

}  // namespace tigd
