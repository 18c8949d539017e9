// Embree objects: a shared device, one BVH per mesh (built once, kept while
// the Python Mesh lives) and a top-level scene of instances built per call.
// The top level is tiny (one instance per mesh), so building it per call
// costs microseconds, re-commits no mesh BVH, and leaves no shared mutable
// state between concurrent renders.
#pragma once
#include <embree3/rtcore.h>

#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "face_clusters.h"
#include "linalg.h"
#include "mesh_edges.h"
#include "params.h"

namespace tigd {

class Device {
  public:
    Device();
    ~Device();
    Device(const Device&) = delete;
    Device& operator=(const Device&) = delete;
    RTCDevice get() const { return device_; }
    // Throws std::runtime_error if Embree reported an error since the last check.
    void check(const char* what) const;
    // The process-wide device; released when no mesh or scene holds it.
    static std::shared_ptr<Device> shared();
    static bool alive();

  private:
    RTCDevice device_ = nullptr;
};

class MeshBVH {
  public:
    // vertices: V*3 (rest frame), faces: F*3 vertex indices (validated in Python)
    MeshBVH(const double* vertices, int64_t num_vertices, const int64_t* faces, int64_t num_faces);
    ~MeshBVH();
    MeshBVH(const MeshBVH&) = delete;
    MeshBVH& operator=(const MeshBVH&) = delete;

    RTCScene scene() const { return scene_; }
    int64_t num_faces() const { return static_cast<int64_t>(faces_.size() / 3); }
    // Both of point() and face_cross() below (zero normal for a degenerate face).
    void surface(uint32_t f, double b1, double b2, Vec3& x, Vec3& normal) const {
        x = point(f, b1, b2);
        normal = face_cross(f);
    }
    Vec3 vertex(uint32_t i) const { return {vertices_[3 * i], vertices_[3 * i + 1], vertices_[3 * i + 2]}; }
    // The rest-frame point at barycentrics (b1, b2) of face f, and the face's unnormalised normal.
    Vec3 point(uint32_t f, double b1, double b2) const {
        const uint32_t* fv = face(f);
        return (1.0 - b1 - b2) * vertex(fv[0]) + b1 * vertex(fv[1]) + b2 * vertex(fv[2]);
    }
    Vec3 face_cross(uint32_t f) const {
        const uint32_t* fv = face(f);
        const Vec3 a = vertex(fv[0]);
        return cross(vertex(fv[1]) - a, vertex(fv[2]) - a);
    }
    // Face f's unit normal (face_cross(f) normalised; kept: every camera hit needs it), or
    // zero for a degenerate face.
    Vec3 unit_normal(uint32_t f) const {
        return {unit_normals_[3 * f], unit_normals_[3 * f + 1], unit_normals_[3 * f + 2]};
    }
    const uint32_t* face(uint32_t f) const { return &faces_[3 * f]; }
    const std::vector<double>& vertices() const { return vertices_; }
    // Edges and their faces; built on first use (only the boundary terms need them).
    const MeshEdges& edges() const;
    // Boxes around clusters of its faces (rest frame); built on first use.
    const std::vector<Box>& clusters() const;
    const std::shared_ptr<Device>& device() const { return device_; }
    // BVHs alive in the process (leak checks).
    static int64_t live_count();

  private:
    std::shared_ptr<Device> device_;
    RTCScene scene_ = nullptr;
    std::vector<double> vertices_;
    std::vector<uint32_t> faces_;
    std::vector<double> unit_normals_;
    mutable std::once_flag edges_once_;
    mutable MeshEdges edges_;
    mutable std::once_flag clusters_once_;
    mutable std::vector<Box> clusters_;
};

// The scene of one render call: the meshes placed by their current poses.
class TopLevel {
  public:
    TopLevel(const std::vector<std::shared_ptr<MeshBVH>>& meshes, const ParamSet& params,
             const std::vector<double>& pivots);
    ~TopLevel();
    TopLevel(const TopLevel&) = delete;
    TopLevel& operator=(const TopLevel&) = delete;
    RTCScene scene() const { return scene_; }
    const MeshBVH& mesh(unsigned id) const { return *meshes_[id]; }
    int num_meshes() const { return static_cast<int>(meshes_.size()); }

  private:
    std::vector<std::shared_ptr<MeshBVH>> meshes_;
    std::shared_ptr<Device> device_;
    RTCScene scene_ = nullptr;
};

}  // namespace tigd
