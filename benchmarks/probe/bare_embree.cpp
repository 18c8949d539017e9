// An independent bare-Embree baseline for the benchmarks (issue 15): the
// simplest fast layout, sharing no code with torchigd. A flat Embree 3 scene
// of the mesh (no instance level), each pixel's spp samples traced as
// rtcIntersect16 packets (one packet of 16 samples of one pixel at a time),
// then one rtcOccluded1 shadow ray per hit facing the point light. Two
// threads over interleaved rows. Returns the number of rays traced.
#include <embree3/rtcore.h>

#include <atomic>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

namespace {
inline uint32_t hash(uint32_t x) {
    x ^= x >> 16; x *= 0x7feb352dU; x ^= x >> 15; x *= 0x846ca68bU; x ^= x >> 16;
    return x;
}
inline float unit(uint32_t x) { return (hash(x) >> 8) * (1.0f / 16777216.0f); }
}  // namespace

extern "C" {

struct Probe {
    RTCDevice device;
    RTCScene scene;
};

void* probe_new(const float* vertices, int64_t nv, const uint32_t* faces, int64_t nf) {
    Probe* p = new Probe;
    p->device = rtcNewDevice(nullptr);
    p->scene = rtcNewScene(p->device);
    rtcSetSceneBuildQuality(p->scene, RTC_BUILD_QUALITY_HIGH);
    RTCGeometry g = rtcNewGeometry(p->device, RTC_GEOMETRY_TYPE_TRIANGLE);
    float* vb = (float*)rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 12, nv);
    uint32_t* ib = (uint32_t*)rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 12, nf);
    for (int64_t i = 0; i < 3 * nv; ++i) vb[i] = vertices[i];
    for (int64_t i = 0; i < 3 * nf; ++i) ib[i] = faces[i];
    rtcCommitGeometry(g);
    rtcAttachGeometry(p->scene, g);
    rtcReleaseGeometry(g);
    rtcCommitScene(p->scene);
    return p;
}

void probe_free(void* handle) {
    Probe* p = (Probe*)handle;
    rtcReleaseScene(p->scene);
    rtcReleaseDevice(p->device);
    delete p;
}

// cam: fx, fy, cx, cy, then R (camera-to-world, row-major 3x3), then the centre; light: position.
int64_t probe_run(void* handle, const double* cam, int width, int height, int spp, const double* light, int threads) {
    Probe* p = (Probe*)handle;
    const double fx = cam[0], fy = cam[1], cx = cam[2], cy = cam[3];
    const double* R = cam + 4;
    const double* C = cam + 13;
    std::atomic<int64_t> total{0};
    auto work = [&](int t) {
        int64_t rays = 0;
        RTCIntersectContext ctx;
        for (int row = t; row < height; row += threads) {
            for (int col = 0; col < width; ++col) {
                for (int s0 = 0; s0 < spp; s0 += 16) {
                    RTCRayHit16 rh;
                    alignas(64) int valid[16];
                    for (int i = 0; i < 16; ++i) {
                        const int s = s0 + i;
                        valid[i] = s < spp ? -1 : 0;
                        const uint32_t key = (uint32_t)((row * width + col) * 1024 + s);
                        const double u = col + unit(key * 2 + 1), v = row + unit(key * 2 + 2);
                        const double dc[3] = {(u - cx) / fx, (v - cy) / fy, 1.0};
                        rh.ray.org_x[i] = (float)C[0]; rh.ray.org_y[i] = (float)C[1]; rh.ray.org_z[i] = (float)C[2];
                        rh.ray.dir_x[i] = (float)(R[0] * dc[0] + R[1] * dc[1] + R[2] * dc[2]);
                        rh.ray.dir_y[i] = (float)(R[3] * dc[0] + R[4] * dc[1] + R[5] * dc[2]);
                        rh.ray.dir_z[i] = (float)(R[6] * dc[0] + R[7] * dc[1] + R[8] * dc[2]);
                        rh.ray.tnear[i] = 0.0f;
                        rh.ray.tfar[i] = INFINITY;
                        rh.ray.mask[i] = 0xFFFFFFFF;
                        rh.ray.flags[i] = 0;
                        rh.ray.time[i] = 0.0f;
                        rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
                        rays += valid[i] ? 1 : 0;
                    }
                    rtcInitIntersectContext(&ctx);
                    ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
                    rtcIntersect16(valid, p->scene, &ctx, &rh);
                    for (int i = 0; i < 16; ++i) {
                        if (!valid[i] || rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) continue;
                        const float t = rh.ray.tfar[i];
                        float x[3] = {rh.ray.org_x[i] + t * rh.ray.dir_x[i], rh.ray.org_y[i] + t * rh.ray.dir_y[i],
                                      rh.ray.org_z[i] + t * rh.ray.dir_z[i]};
                        float n[3] = {rh.hit.Ng_x[i], rh.hit.Ng_y[i], rh.hit.Ng_z[i]};
                        const float nl = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
                        if (n[0] * rh.ray.dir_x[i] + n[1] * rh.ray.dir_y[i] + n[2] * rh.ray.dir_z[i] > 0)
                            for (float& c : n) c = -c;
                        const float l[3] = {(float)light[0] - x[0], (float)light[1] - x[1], (float)light[2] - x[2]};
                        if (n[0] * l[0] + n[1] * l[1] + n[2] * l[2] <= 0) continue;
                        RTCRay sr;
                        const float eps = 1e-4f * (std::fabs(x[0]) + std::fabs(x[1]) + std::fabs(x[2]) + 1.0f) / nl;
                        sr.org_x = x[0] + eps * n[0]; sr.org_y = x[1] + eps * n[1]; sr.org_z = x[2] + eps * n[2];
                        sr.dir_x = (float)light[0] - sr.org_x; sr.dir_y = (float)light[1] - sr.org_y;
                        sr.dir_z = (float)light[2] - sr.org_z;
                        sr.tnear = 0.0f;
                        sr.tfar = 1.0f - 1e-4f;
                        sr.mask = 0xFFFFFFFF;
                        sr.flags = 0;
                        sr.time = 0.0f;
                        rtcInitIntersectContext(&ctx);
                        rtcOccluded1(p->scene, &ctx, &sr);
                        ++rays;
                    }
                }
            }
        }
        total += rays;
    };
    std::vector<std::thread> pool;
    for (int t = 0; t < threads; ++t) pool.emplace_back(work, t);
    for (auto& th : pool) th.join();
    return total;
}
}
