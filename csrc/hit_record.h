// Turning an Embree hit into a HitRecord (rest-frame point, unit normal
// facing the viewer), and single rays for the few rays of the boundary
// terms (the camera samples use the 16-wide packets of integrator.cpp).
#pragma once
#include <embree3/rtcore.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "embree_scene.h"
#include "params.h"
#include "ray_packet.h"

namespace tigd {

// The hit of mesh m, face f at barycentrics (b1, b2), seen along `view_dir`
// (world). False for a degenerate face (treated as a miss).
inline bool make_hit_record(const TopLevel& top, const Settings& s, const ParamSet& p, unsigned m, unsigned f,
                            double b1, double b2, const Vec3& view_dir, HitRecord& rec, Vec3& xw, Vec3& nw) {
    Vec3 x, n;
    top.mesh(m).surface(f, b1, b2, x, n);
    const double len = length(n);
    if (!(len > 0) || !std::isfinite(len)) return false;
    n = (1.0 / len) * n;
    const int mi = static_cast<int>(m);
    const Mat3 R = p.mesh_R(mi);
    const Vec3 pivot = ParamSet::load_vec(&s.pivots[3 * m]);
    nw = mul(R, n);
    if (dot(nw, view_dir) > 0) { n = -n; nw = -nw; }  // geometric normal faces the viewer
    xw = mul(R, x - pivot) + pivot + p.mesh_t(mi);
    rec.x_rest = x;
    rec.n_rest = n;
    rec.mesh = static_cast<int32_t>(m);
    rec.visible = 0;
    return true;
}

// Shadow-ray origin on mesh m: off the surface by more than float32 rounding of the hit.
inline Vec3 shadow_origin(const Settings& s, int m, const Vec3& x, const Vec3& n) {
    const double scale = std::max({std::fabs(x.x), std::fabs(x.y), std::fabs(x.z)});
    return x + (s.ray_eps(m) + kFloatOffset * scale) * n;
}

inline RTCRay single_ray(const Vec3& o, const Vec3& dir, double tnear, double tfar) {
    RTCRay r;
    r.org_x = static_cast<float>(o.x); r.org_y = static_cast<float>(o.y); r.org_z = static_cast<float>(o.z);
    r.dir_x = static_cast<float>(dir.x); r.dir_y = static_cast<float>(dir.y); r.dir_z = static_cast<float>(dir.z);
    r.tnear = static_cast<float>(tnear);
    r.tfar = static_cast<float>(tfar);
    r.time = 0.0f;
    r.mask = 0xFFFFFFFFu;
    r.id = 0;
    r.flags = 0;
    return r;
}

// Faces a ray ignores: those of the edge or curve being sampled (rounding can
// put a grazing ray on them).
struct SkipFaces {
    int mesh[2] = {-1, -1};
    int64_t face[2] = {-1, -1};
    bool has(unsigned m, unsigned f) const {
        for (int k = 0; k < 2; ++k)
            if (mesh[k] == static_cast<int>(m) && face[k] == static_cast<int64_t>(f)) return true;
        return false;
    }
};

struct SingleHit {
    bool hit = false;
    unsigned mesh = 0, face = 0;
    double b1 = 0, b2 = 0, t = 0;
};

inline SingleHit first_hit(const TopLevel& top, const Vec3& o, const Vec3& dir, double tnear,
                           double tfar = std::numeric_limits<double>::infinity()) {
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    RTCRayHit rh;
    rh.ray = single_ray(o, dir, tnear, tfar);
    rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
    rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
    rtcIntersect1(top.scene(), &ctx, &rh);
    SingleHit h;
    if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) return h;
    h.hit = true;
    h.mesh = rh.hit.instID[0];
    h.face = rh.hit.primID;
    h.b1 = rh.hit.u;
    h.b2 = rh.hit.v;
    h.t = rh.ray.tfar;
    return h;
}

// First hit along o + t dir, t in (tnear, tfar), that is not one of `skip`.
inline SingleHit first_hit_except(const TopLevel& top, const Vec3& o, const Vec3& dir, double tnear, double tfar,
                                  const SkipFaces& skip) {
    for (int tries = 0; tries < 4; ++tries) {
        const SingleHit h = first_hit(top, o, dir, tnear, tfar);
        if (!h.hit || !skip.has(h.mesh, h.face)) return h;
        tnear = h.t * (1.0 + 1e-6) + 1e-30;
    }
    return SingleHit{};
}

// Whether anything lies on o + t dir for t in (0, tfar).
inline bool occluded(const TopLevel& top, const Vec3& o, const Vec3& dir, double tfar) {
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    RTCRay r = single_ray(o, dir, 0.0, tfar);
    rtcOccluded1(top.scene(), &ctx, &r);
    return r.tfar < 0;
}

// Bit l set when light l is above the surface and unoccluded (as in the camera samples).
inline uint64_t light_visibility(const TopLevel& top, const Settings& s, const ParamSet& p, int m, const Vec3& xw,
                                 const Vec3& nw) {
    uint64_t bits = 0;
    for (int l = 0; l < p.num_lights; ++l) {
        const Vec3 lp = p.light_p(l);
        if (!(dot(nw, lp - xw) > 0)) continue;
        const Vec3 o = shadow_origin(s, m, xw, nw);
        if (!occluded(top, o, lp - o, kShadowRayEnd)) bits |= uint64_t{1} << l;
    }
    return bits;
}

}  // namespace tigd
