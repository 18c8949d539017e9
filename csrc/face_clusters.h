// Boxes around clusters of a mesh's nearby faces (rest frame): a coarse outline
// of where its surface is, from which the image region where a camera ray can
// meet the mesh is bounded (screen_bounds.h). Built once a mesh.
#pragma once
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

}  // namespace tigd
