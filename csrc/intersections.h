// Where two meshes pass through each other (a sphere pushed into a floor),
// their intersection curve is an occlusion boundary that is no mesh edge: on
// one side of it in the image one surface is in front, on the other side the
// other one, and the curve moves with neither. This finds the curve as world
// segments, one per pair of intersecting triangles; the boundary terms sample
// them like silhouette edges.
#pragma once
#include <cstdint>
#include <vector>

#include "embree_scene.h"
#include "params.h"

namespace tigd {

struct IntersectionSegment {
    int mesh[2] = {0, 0};
    uint32_t face[2] = {0, 0};
    Vec3 a, b;  // world end points of the segment
};

// Segments of the mesh pairs (i, j) listed in `pairs` (2 per pair), at the pose p.
// Only the triangles inside the overlap of the two meshes' world boxes are tested.
std::vector<IntersectionSegment> intersection_segments(const TopLevel& top, const Settings& s, const ParamSet& p,
                                                       const std::vector<int>& pairs);

// World bounding box of mesh m at the pose p.
void world_bounds(const MeshBVH& mesh, const Settings& s, const ParamSet& p, int m, Vec3& lo, Vec3& hi);

}  // namespace tigd
