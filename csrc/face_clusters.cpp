#include "face_clusters.h"

#include <algorithm>
#include <numeric>

namespace tigd {

namespace {
Vec3 vertex(const std::vector<double>& v, uint32_t i) { return {v[3 * i], v[3 * i + 1], v[3 * i + 2]}; }

void grow(Box& b, const Vec3& p) {
    for (int a = 0; a < 3; ++a) {
        b.lo[a] = std::min(b.lo[a], p[a]);
        b.hi[a] = std::max(b.hi[a], p[a]);
    }
}

Box empty_box() { return {{INFINITY, INFINITY, INFINITY}, {-INFINITY, -INFINITY, -INFINITY}}; }
}  // namespace

std::vector<Box> face_clusters(const std::vector<double>& vertices, const std::vector<uint32_t>& faces,
                               int max_clusters) {
    const size_t F = faces.size() / 3;
    std::vector<Box> out;
    if (F == 0) return out;
    std::vector<Vec3> centroid(F);
    for (size_t f = 0; f < F; ++f)
        centroid[f] = (1.0 / 3) * (vertex(vertices, faces[3 * f]) + vertex(vertices, faces[3 * f + 1]) +
                                   vertex(vertices, faces[3 * f + 2]));
    std::vector<uint32_t> order(F);
    std::iota(order.begin(), order.end(), 0u);
    const size_t leaf = std::max<size_t>(1, (F + max_clusters - 1) / max_clusters);
    // ranges [begin, end) of `order` still to split, depth first
    std::vector<std::pair<size_t, size_t>> todo{{0, F}};
    while (!todo.empty()) {
        const auto [begin, end] = todo.back();
        todo.pop_back();
        if (end - begin <= leaf) {
            Box b = empty_box();
            for (size_t i = begin; i < end; ++i)
                for (int k = 0; k < 3; ++k) grow(b, vertex(vertices, faces[3 * order[i] + k]));
            out.push_back(b);
            continue;
        }
        Box c = empty_box();
        for (size_t i = begin; i < end; ++i) grow(c, centroid[order[i]]);
        const Vec3 ext = c.hi - c.lo;
        const int axis = ext.x >= ext.y && ext.x >= ext.z ? 0 : (ext.y >= ext.z ? 1 : 2);
        const size_t mid = begin + (end - begin) / 2;
        std::nth_element(order.begin() + begin, order.begin() + mid, order.begin() + end,
                         [&](uint32_t a, uint32_t b) { return centroid[a][axis] < centroid[b][axis]; });
        todo.push_back({begin, mid});
        todo.push_back({mid, end});
    }
    return out;
}

}  // namespace tigd
