#include "face_clusters.h"

#include <algorithm>
#include <numeric>
#include <utility>

namespace tigd {

std::vector<Box> face_clusters(const std::vector<double>& vertices, const std::vector<uint32_t>& faces,
                               int max_clusters) {
    const size_t F = faces.size() / 3;
    std::vector<Box> out;
    if (F == 0) return out;
    // flat arrays and plain indexing (Vec3's operator[] branches: the splits took 1.4x as long)
    std::vector<double> centroid(3 * F);
    for (size_t f = 0; f < F; ++f)
        for (int a = 0; a < 3; ++a)
            centroid[3 * f + a] = (vertices[3 * faces[3 * f] + a] + vertices[3 * faces[3 * f + 1] + a] +
                                   vertices[3 * faces[3 * f + 2] + a]) / 3.0;
    std::vector<uint32_t> order(F);
    std::iota(order.begin(), order.end(), 0u);
    const size_t leaf = std::max<size_t>(1, (F + max_clusters - 1) / max_clusters);
    // ranges [begin, end) of `order` still to split, depth first
    std::vector<std::pair<size_t, size_t>> todo{{0, F}};
    while (!todo.empty()) {
        const auto [begin, end] = todo.back();
        todo.pop_back();
        double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
        if (end - begin <= leaf) {
            for (size_t i = begin; i < end; ++i)
                for (int k = 0; k < 3; ++k) {
                    const double* p = &vertices[3 * faces[3 * order[i] + k]];
                    for (int a = 0; a < 3; ++a) {
                        lo[a] = std::min(lo[a], p[a]);
                        hi[a] = std::max(hi[a], p[a]);
                    }
                }
            out.push_back({{lo[0], lo[1], lo[2]}, {hi[0], hi[1], hi[2]}});
            continue;
        }
        for (size_t i = begin; i < end; ++i)
            for (int a = 0; a < 3; ++a) {
                lo[a] = std::min(lo[a], centroid[3 * order[i] + a]);
                hi[a] = std::max(hi[a], centroid[3 * order[i] + a]);
            }
        const double ex = hi[0] - lo[0], ey = hi[1] - lo[1], ez = hi[2] - lo[2];
        const int axis = ex >= ey && ex >= ez ? 0 : (ey >= ez ? 1 : 2);
        const size_t mid = begin + (end - begin) / 2;
        const double* key = centroid.data() + axis;
        std::nth_element(order.begin() + begin, order.begin() + mid, order.begin() + end,
                         [key](uint32_t a, uint32_t b) { return key[3 * a] < key[3 * b]; });
        todo.push_back({begin, mid});
        todo.push_back({mid, end});
    }
    return out;
}

}  // namespace tigd
