// Filling Embree's 16-wide ray packets, one lane at a time.
#pragma once
#include <embree3/rtcore.h>

#include <limits>

#include "linalg.h"

namespace tigd {

// A shadow ray toward a light at o + dir stops here (in units of |dir|), just
// short of the light; the packet and the single-ray paths share it.
constexpr float kShadowRayEnd = 1.0f - 1e-4f;

// A first-hit ray from o along dir (unnormalised: t is in units of |dir|).
inline void set_hit_lane(RTCRayHit16& rh, int i, const Vec3& o, const Vec3& dir) {
    rh.ray.org_x[i] = static_cast<float>(o.x);
    rh.ray.org_y[i] = static_cast<float>(o.y);
    rh.ray.org_z[i] = static_cast<float>(o.z);
    rh.ray.dir_x[i] = static_cast<float>(dir.x);
    rh.ray.dir_y[i] = static_cast<float>(dir.y);
    rh.ray.dir_z[i] = static_cast<float>(dir.z);
    rh.ray.tnear[i] = 0.0f;
    rh.ray.tfar[i] = std::numeric_limits<float>::infinity();
    rh.ray.time[i] = 0.0f;
    rh.ray.mask[i] = 0xFFFFFFFFu;
    rh.ray.id[i] = i;
    rh.ray.flags[i] = 0;
    rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
    rh.hit.instID[0][i] = RTC_INVALID_GEOMETRY_ID;
}

// A shadow ray from o along dir for t in (tnear, tfar) (a point light's stops just short of it).
inline void set_shadow_lane(RTCRay16& sr, int i, const Vec3& o, const Vec3& dir, float tnear, float tfar) {
    sr.org_x[i] = static_cast<float>(o.x);
    sr.org_y[i] = static_cast<float>(o.y);
    sr.org_z[i] = static_cast<float>(o.z);
    sr.dir_x[i] = static_cast<float>(dir.x);
    sr.dir_y[i] = static_cast<float>(dir.y);
    sr.dir_z[i] = static_cast<float>(dir.z);
    sr.tnear[i] = tnear;
    sr.tfar[i] = tfar;
    sr.time[i] = 0.0f;
    sr.mask[i] = 0xFFFFFFFFu;
    sr.id[i] = i;
    sr.flags[i] = 0;
}

}  // namespace tigd
