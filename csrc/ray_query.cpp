#include "ray_query.h"

#include <algorithm>
#include <limits>

#include "ray_packet.h"

namespace tigd {

RayHits intersect_rays(const TopLevel& scene, const double* org, const double* dir, int64_t n, int threads,
                       const Poll& poll) {
    RayHits out;
    out.t.assign(n, std::numeric_limits<double>::infinity());
    out.mesh.assign(n, -1);
    out.face.assign(n, -1);
    out.bary.assign(2 * n, 0.0);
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
                    set_hit_lane(rh, i, Vec3{org[3 * k], org[3 * k + 1], org[3 * k + 2]},
                                 Vec3{dir[3 * k], dir[3 * k + 1], dir[3 * k + 2]});
                }
                rtcIntersect16(valid, scene.scene(), &ctx, &rh);
                for (int i = 0; i < 16; ++i) {
                    const int64_t r = 16 * p + i;
                    if (r >= n || rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) continue;
                    out.t[r] = rh.ray.tfar[i];
                    out.mesh[r] = static_cast<int32_t>(rh.hit.instID[0][i]);
                    out.face[r] = static_cast<int32_t>(rh.hit.primID[i]);
                    out.bary[2 * r] = rh.hit.u[i];
                    out.bary[2 * r + 1] = rh.hit.v[i];
                }
            }
        },
        poll);
    return out;
}

}  // namespace tigd
