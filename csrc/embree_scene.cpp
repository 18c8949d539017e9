#include "embree_scene.h"

#include <atomic>
#include <mutex>
#include <stdexcept>

namespace tigd {

namespace {
// Embree reports errors through a callback, possibly from its build threads;
// keep the last message so the call that caused it can raise it.
std::mutex g_error_mutex;
std::atomic<int64_t> g_live_bvhs{0};
std::mutex g_device_mutex;
std::weak_ptr<Device> g_device;
std::string g_last_error;

void on_embree_error(void*, RTCError code, const char* message) {
    std::lock_guard<std::mutex> lock(g_error_mutex);
    g_last_error = "Embree error " + std::to_string(static_cast<int>(code)) + ": " + (message ? message : "");
}
}  // namespace

Device::Device() {
    // Embree's own threads only build BVHs; tracing runs on our threads.
    device_ = rtcNewDevice(nullptr);
    if (!device_) throw std::runtime_error("could not create an Embree device");
    rtcSetDeviceErrorFunction(device_, on_embree_error, nullptr);
}

Device::~Device() { rtcReleaseDevice(device_); }

void Device::check(const char* what) const {
    std::lock_guard<std::mutex> lock(g_error_mutex);
    if (!g_last_error.empty()) {
        std::string msg = std::string(what) + ": " + g_last_error;
        g_last_error.clear();
        throw std::runtime_error(msg);
    }
}

std::shared_ptr<Device> Device::shared() {
    std::lock_guard<std::mutex> lock(g_device_mutex);
    std::shared_ptr<Device> dev = g_device.lock();
    if (!dev) {
        dev = std::make_shared<Device>();
        g_device = dev;
    }
    return dev;
}

bool Device::alive() {
    std::lock_guard<std::mutex> lock(g_device_mutex);
    return !g_device.expired();
}

int64_t MeshBVH::live_count() { return g_live_bvhs.load(); }

MeshBVH::MeshBVH(const double* vertices, int64_t num_vertices, const int64_t* faces, int64_t num_faces)
    : device_(Device::shared()),
      vertices_(vertices, vertices + 3 * num_vertices),
      faces_(3 * num_faces) {
    for (int64_t i = 0; i < 3 * num_faces; ++i) faces_[i] = static_cast<uint32_t>(faces[i]);
    unit_normals_.assign(3 * num_faces, 0.0);
    for (int64_t f = 0; f < num_faces; ++f) {
        const Vec3 n = face_cross(static_cast<uint32_t>(f));
        const double len = length(n);
        if (!(len > 0) || !std::isfinite(len)) continue;
        const Vec3 u = (1.0 / len) * n;  // the arithmetic make_hit_record had
        for (int k = 0; k < 3; ++k) unit_normals_[3 * f + k] = u[k];
    }
    RTCGeometry geom = rtcNewGeometry(device_->get(), RTC_GEOMETRY_TYPE_TRIANGLE);
    float* vb = static_cast<float*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3,
                                                            3 * sizeof(float), num_vertices));
    unsigned* ib = static_cast<unsigned*>(
        rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), num_faces));
    if (!vb || !ib) {
        rtcReleaseGeometry(geom);
        device_->check("allocating mesh buffers");
        throw std::runtime_error("allocating mesh buffers failed");
    }
    for (int64_t i = 0; i < 3 * num_vertices; ++i) vb[i] = static_cast<float>(vertices_[i]);
    for (int64_t i = 0; i < 3 * num_faces; ++i) ib[i] = faces_[i];
    rtcCommitGeometry(geom);
    scene_ = rtcNewScene(device_->get());
    rtcSetSceneBuildQuality(scene_, RTC_BUILD_QUALITY_HIGH);
    rtcSetSceneFlags(scene_, RTC_SCENE_FLAG_ROBUST);
    rtcAttachGeometry(scene_, geom);
    rtcReleaseGeometry(geom);
    rtcCommitScene(scene_);
    device_->check("building the mesh BVH");
    ++g_live_bvhs;
}

MeshBVH::~MeshBVH() {
    if (scene_) rtcReleaseScene(scene_);
    --g_live_bvhs;
}

const MeshEdges& MeshBVH::edges() const {
    std::call_once(edges_once_, [this] { edges_ = build_mesh_edges(vertices_, faces_); });
    return edges_;
}

const std::vector<Box>& MeshBVH::clusters() const {
    // 128 boxes: a tight outline of a framed mesh's image for a few microseconds of projection a view
    std::call_once(clusters_once_, [this] { clusters_ = face_clusters(vertices_, faces_, 128); });
    return clusters_;
}

TopLevel::TopLevel(const std::vector<std::shared_ptr<MeshBVH>>& meshes, const ParamSet& params,
                   const std::vector<double>& pivots)
    : meshes_(meshes), device_(Device::shared()) {
    scene_ = rtcNewScene(device_->get());
    rtcSetSceneFlags(scene_, RTC_SCENE_FLAG_ROBUST);
    for (size_t m = 0; m < meshes.size(); ++m) {
        // x_world = R (x - pivot) + pivot + t = R x + (pivot + t - R pivot)
        const Mat3 R = params.mesh_R(static_cast<int>(m));
        const Vec3 pivot = ParamSet::load_vec(&pivots[3 * m]);
        const Vec3 offset = pivot + params.mesh_t(static_cast<int>(m)) - mul(R, pivot);
        float xfm[12];  // column-major 3x4
        for (int col = 0; col < 3; ++col)
            for (int row = 0; row < 3; ++row) xfm[3 * col + row] = static_cast<float>(R.m[row][col]);
        for (int row = 0; row < 3; ++row) xfm[9 + row] = static_cast<float>(offset[row]);
        RTCGeometry inst = rtcNewGeometry(device_->get(), RTC_GEOMETRY_TYPE_INSTANCE);
        rtcSetGeometryInstancedScene(inst, meshes[m]->scene());
        rtcSetGeometryTimeStepCount(inst, 1);
        rtcSetGeometryTransform(inst, 0, RTC_FORMAT_FLOAT3X4_COLUMN_MAJOR, xfm);
        rtcCommitGeometry(inst);
        rtcAttachGeometryByID(scene_, inst, static_cast<unsigned>(m));
        rtcReleaseGeometry(inst);
    }
    rtcCommitScene(scene_);
    device_->check("building the top-level scene");
}

TopLevel::~TopLevel() {
    if (scene_) rtcReleaseScene(scene_);
}

}  // namespace tigd
