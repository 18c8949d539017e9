// The geometric edge structure of a triangle mesh, built from positions, not
// from how the file encodes them: vertices are welded by position (files
// split them along UV seams, flat-shaded glTF and STL split them at every
// face), faces that repeat the same welded triangle (a double-sided card made
// of two copies) count once, and nothing depends on face winding. The
// boundary terms sample its edges and the scene analysis (terms="auto")
// reads its flags, so the two cannot disagree.
#pragma once
#include <cmath>
#include <cstdint>
#include <vector>

#include "linalg.h"

namespace tigd {

struct MeshEdges {
    static constexpr int64_t kNone = -1;  // open boundary: only one face
    // welded vertices: positions (rest frame) and the welded id of each input vertex
    std::vector<Vec3> point;
    std::vector<uint32_t> weld;
    // edges with one or two faces (edges with three or more are left out:
    // no side of them is "outside"); per edge its welded end points, its
    // faces (input face ids) and the welded vertex opposite the edge in each face
    std::vector<uint32_t> vertex;    // 2 per edge
    std::vector<int64_t> face;       // 2 per edge; face[2e + 1] == kNone on an open boundary
    std::vector<uint32_t> opposite;  // 2 per edge (the second unused on an open boundary)
    int64_t non_manifold = 0;        // edges with three or more faces (skipped)
    int64_t open = 0;                // edges with one face (an open boundary)
    bool convex = false;             // closed, connected, orientable and locally convex everywhere
    bool planar = false;             // every vertex in one plane
    double size = 0;                 // bounding-box diagonal (rest frame)
    Vec3 centre;                     // bounding-box centre (rest frame)
    // Per edge, its two faces' planes as seen along the edge: n_k = (b - a) x
    // (opposite_k - a) and offset_k = n_k . (a - centre). The side of the
    // plane through an eye and the edge on which opposite vertex k lies is then
    // offset_k - n_k . (eye - centre): two dot products per edge and eye in
    // one contiguous stream, instead of four gathered points and a cross product.
    struct FacePlanes {
        Vec3 n[2];
        double offset[2];
    };
    std::vector<FacePlanes> planes;
    // The same planes scaled to a unit 1-norm normal, in float32, one array per component:
    // the scan of every edge for contours reads half the bytes, in SIMD lanes (contour_candidates).
    struct Planes32 {
        std::vector<float> n0[3], n1[3], offset0, offset1;
    };
    Planes32 planes32;
    double half_extent = 0;          // largest |p - centre| per axis over the welded points
    int64_t size_edges() const { return static_cast<int64_t>(vertex.size() / 2); }
    Vec3 end(int64_t e, int k) const { return point[vertex[2 * e + k]]; }
    Vec3 opposite_point(int64_t e, int k) const { return point[opposite[2 * e + k]]; }
};

// vertices: V*3, faces: F*3 (indices validated by the caller).
MeshEdges build_mesh_edges(const std::vector<double>& vertices, const std::vector<uint32_t>& faces);

// Sides s0, s1 of the edge's two opposite vertices with respect to a plane
// through the edge: a contour when they agree (or on an open boundary).
inline bool contour_from_sides(const MeshEdges& E, int64_t e, double s0, double s1, int& inside) {
    inside = 0;
    if (E.face[2 * e + 1] == MeshEdges::kNone) return true;
    inside = std::fabs(s0) >= std::fabs(s1) ? 0 : 1;
    return s0 * s1 >= 0 && (s0 != 0 || s1 != 0);
}

// Whether edge e is a contour generator seen from an eye (rest frame; `eye_c`
// is the eye minus E.centre, see MeshEdges::planes): both of its faces lie on
// the same side of the plane through the eye and the edge (or it is an open
// boundary). Independent of winding. `inside` gets the index k (0 or 1) of
// the face whose opposite vertex lies farthest from that plane: it tells on
// which side of the edge the surface is.
inline bool is_contour_from_point(const MeshEdges& E, int64_t e, const Vec3& eye_c, int& inside) {
    const MeshEdges::FacePlanes& f = E.planes[e];
    return contour_from_sides(E, e, f.offset[0] - dot(f.n[0], eye_c), f.offset[1] - dot(f.n[1], eye_c), inside);
}
// The same seen from infinitely far along `direction` (a directional light).
inline bool is_contour_from_direction(const MeshEdges& E, int64_t e, const Vec3& direction, int& inside) {
    const MeshEdges::FacePlanes& f = E.planes[e];
    return contour_from_sides(E, e, dot(f.n[0], direction), dot(f.n[1], direction), inside);
}

// Every edge that is_contour_from_point (or, with `point` false, is_contour_from_direction,
// `eye` then the direction) could accept, in increasing order: all contours, and the few
// edges whose float32 test lies within rounding of a sign change; open boundaries (whose
// two planes agree) and degenerate faces (whose scaled plane is zero) are always among them.
// Callers decide each in double.
void contour_candidates(const MeshEdges& E, const Vec3& eye, bool point, std::vector<int64_t>& out);

// f(e, inside) for every contour edge seen from a point (`eye`: minus E.centre) or, with
// `point` false, along a direction (`eye`: the direction), in increasing order: the
// candidates of the float32 prefilter decided in double. `prefilter` false tests every
// edge in double instead (the same edges; tests compare the two). Returns how many
// edges the double test saw.
template <class F>
inline size_t for_each_contour(const MeshEdges& E, const Vec3& eye, bool point, F&& f, bool prefilter = true) {
    std::vector<int64_t> maybe;
    if (prefilter) {
        contour_candidates(E, eye, point, maybe);
    } else {
        maybe.resize(static_cast<size_t>(E.size_edges()));
        for (int64_t e = 0; e < E.size_edges(); ++e) maybe[static_cast<size_t>(e)] = e;
    }
    constexpr size_t kAhead = 8;  // candidates lie far apart in the edge arrays: their data is fetched ahead
    for (size_t i = 0; i < maybe.size(); ++i) {
        if (i + kAhead < maybe.size()) {
            const size_t a = static_cast<size_t>(maybe[i + kAhead]);
            __builtin_prefetch(&E.planes[a]);  // 64 bytes, not always in one line
            __builtin_prefetch(reinterpret_cast<const char*>(E.planes.data() + a + 1) - 1);
            __builtin_prefetch(&E.face[2 * a]);
            __builtin_prefetch(&E.vertex[2 * a]);
            __builtin_prefetch(&E.opposite[2 * a]);
        }
        const int64_t e = maybe[i];
        int inside;
        if (point ? is_contour_from_point(E, e, eye, inside) : is_contour_from_direction(E, e, eye, inside)) f(e, inside);
    }
    return maybe.size();
}

}  // namespace tigd
