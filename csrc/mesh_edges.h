// Edge topology of a triangle mesh, for the boundary terms: which two faces
// meet at every edge, and whether the mesh is a closed convex surface (then
// it cannot occlude or shadow itself, so scene analysis can skip it; so
// can a planar mesh).
#pragma once
#include <cstdint>
#include <vector>

namespace tigd {

struct MeshEdges {
    static constexpr int64_t kNone = -1;        // open boundary: only one face
    static constexpr int64_t kNonManifold = -2;  // three or more faces: skipped by the boundary terms
    std::vector<uint32_t> vertex;  // 2 per edge
    std::vector<int64_t> face;     // 2 per edge; face[2e + 1] is kNone or kNonManifold when not a 2-face edge
    bool convex = false;           // closed, connected, consistently oriented, locally convex everywhere
    bool planar = false;           // every vertex in one plane
    std::vector<double> face_normal;  // 3 per face, unnormalised (rest frame): contour tests need only signs
    int64_t size() const { return static_cast<int64_t>(vertex.size() / 2); }
};

// vertices: V*3, faces: F*3 (indices validated by the caller).
MeshEdges build_mesh_edges(const std::vector<double>& vertices, const std::vector<uint32_t>& faces);

}  // namespace tigd
