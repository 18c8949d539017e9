// Boxes around clusters of a mesh's nearby faces (rest frame): a coarse outline
// of where its surface is, from which the image region where a camera ray can
// meet the mesh is bounded (screen_bounds.h). Built once a mesh.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "linalg.h"

namespace tigd {

struct Box {
    Vec3 lo, hi;
};

// About `max_clusters` boxes (at most twice that) that together hold every face: the faces split in halves by
// their centroids along the widest axis, recursively.
std::vector<Box> face_clusters(const std::vector<double>& vertices, const std::vector<uint32_t>& faces,
                               int max_clusters);

// The world box around rest box b placed by x_world = R (x - pivot) + pivot + t (its 8 corners').
inline Box placed_box(const Box& b, const Mat3& R, const Vec3& pivot, const Vec3& t) {
    Box out{{INFINITY, INFINITY, INFINITY}, {-INFINITY, -INFINITY, -INFINITY}};
    for (int c = 0; c < 8; ++c) {
        const Vec3 x{c & 1 ? b.hi.x : b.lo.x, c & 2 ? b.hi.y : b.lo.y, c & 4 ? b.hi.z : b.lo.z};
        const Vec3 w = mul(R, x - pivot) + pivot + t;
        for (int a = 0; a < 3; ++a) {
            out.lo[a] = std::min(out.lo[a], w[a]);
            out.hi[a] = std::max(out.hi[a], w[a]);
        }
    }
    return out;
}

}  // namespace tigd
