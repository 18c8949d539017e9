#include "ray_query.h"

#include <algorithm>
#include <limits>

namespace tigd {

RayHits intersect_rays(const TopLevel& scene, const double* org, const double* dir, int64_t n, int threads,
                       const Poll& poll) {
    RayHits out;
    out.t.assign(n, std::numeric_limits<double>::infinity());
    out.mesh.assign(n, -1);
    out.face.assign(n, -1);
    const int64_t packets = (n + 15) / 16;
    constexpr int64_t kPacketsPerTask = 256;
    const int tasks = static_cast<int>((packets + kPacketsPerTask - 1) / kPacketsPerTask);
    parallel_for(
        tasks, threads,
        [&](int task) {
            RTCIntersectContext ctx;
            rtcInitIntersectContext(&ctx);
            const int64_t p1 = std::min(packets, (task + 1) * kPacketsPerTask);
            for (int64_t p = task * kPacketsPerTask; p < p1; ++p) {
                RTCRayHit16 rh;
                alignas(64) int valid[16];
                for (int i = 0; i < 16; ++i) {
                    const int64_t r = 16 * p + i;
                    valid[i] = r < n ? -1 : 0;
                    const int64_t k = r < n ? r : 0;
                    rh.ray.org_x[i] = float(org[3 * k]);
                    rh.ray.org_y[i] = float(org[3 * k + 1]);
                    rh.ray.org_z[i] = float(org[3 * k + 2]);
                    rh.ray.dir_x[i] = float(dir[3 * k]);
                    rh.ray.dir_y[i] = float(dir[3 * k + 1]);
                    rh.ray.dir_z[i] = float(dir[3 * k + 2]);
                    rh.ray.tnear[i] = 0.0f;
                    rh.ray.tfar[i] = std::numeric_limits<float>::infinity();
                    rh.ray.time[i] = 0.0f;
                    rh.ray.mask[i] = 0xFFFFFFFFu;
                    rh.ray.id[i] = i;
                    rh.ray.flags[i] = 0;
                    rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
                    rh.hit.instID[0][i] = RTC_INVALID_GEOMETRY_ID;
                }
                rtcIntersect16(valid, scene.scene(), &ctx, &rh);
                for (int i = 0; i < 16; ++i) {
                    const int64_t r = 16 * p + i;
                    if (r >= n || rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) continue;
                    out.t[r] = rh.ray.tfar[i];
                    out.mesh[r] = static_cast<int32_t>(rh.hit.instID[0][i]);
                    out.face[r] = static_cast<int32_t>(rh.hit.primID[i]);
                }
            }
        },
        poll);
    return out;
}

}  // namespace tigd
