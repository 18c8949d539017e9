// Arbitrary rays against the placed meshes: first hits only. Used by
// torchigd.intersect (debugging, tests against an independent tracer).
#pragma once
#include <cstdint>
#include <vector>

#include "embree_scene.h"
#include "parallel.h"

namespace tigd {

struct RayHits {
    std::vector<double> t;       // distance along the (unnormalised) direction; inf on a miss
    std::vector<int32_t> mesh;   // -1 on a miss
    std::vector<int32_t> face;   // -1 on a miss
    std::vector<double> bary;    // 2 per ray: barycentrics (b1, b2) on the face (0 on a miss)
};

RayHits intersect_rays(const TopLevel& scene, const double* origins, const double* directions, int64_t n,
                       int threads, const Poll& poll);

}  // namespace tigd
