// Turning an Embree hit into a HitRecord (rest-frame point, unit normal
// facing the viewer, face and barycentrics), the shadow ray of a hit toward
// each kind of light, and single rays for the few rays of the boundary terms
// (the camera samples use the 16-wide packets of integrator.cpp).
#pragma once
#include <embree3/rtcore.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "appearance.h"
#include "embree_scene.h"
#include "params.h"
#include "ray_packet.h"
#include "shading.h"

namespace tigd {

// The hit of mesh m, face f at barycentrics (b1, b2), seen along `view_dir`
// (world). False for a degenerate face (treated as a miss).
inline bool make_hit_record(const TopLevel& top, const Settings& s, const ParamSet& p, unsigned m, unsigned f,
                            double b1, double b2, const Vec3& view_dir, HitRecord& rec, Vec3& xw, Vec3& nw) {
    const MeshBVH& mesh = top.mesh(m);
    Vec3 n = mesh.unit_normal(f);
    if (n.x == 0 && n.y == 0 && n.z == 0) return false;
    const Vec3 x = mesh.point(f, b1, b2);
    const int mi = static_cast<int>(m);
    const Mat3 R = p.mesh_R(mi);
    const Vec3 pivot = ParamSet::load_vec(&s.pivots[3 * m]);
    nw = mul(R, n);
    if (dot(nw, view_dir) > 0) { n = -n; nw = -nw; }  // geometric normal faces the viewer
    xw = mul(R, x - pivot) + pivot + p.mesh_t(mi);
    rec.x_rest = x;
    rec.n_rest = n;
    rec.mesh = static_cast<int32_t>(m);
    rec.face = f;
    rec.b1 = static_cast<float>(b1);
    rec.b2 = static_cast<float>(b2);
    rec.visible = 0;
    return true;
}

// The barycentrics (b1, b2) of the rest-frame point x on face f of `mesh` (x on the face's plane).
inline void barycentrics(const MeshBVH& mesh, uint32_t f, const Vec3& x, double& b1, double& b2) {
    const uint32_t* fv = mesh.face(f);
    const Vec3 a = mesh.vertex(fv[0]), e1 = mesh.vertex(fv[1]) - a, e2 = mesh.vertex(fv[2]) - a, q = x - a;
    const double d11 = dot(e1, e1), d12 = dot(e1, e2), d22 = dot(e2, e2), det = d11 * d22 - d12 * d12;
    b1 = det != 0 ? (d22 * dot(q, e1) - d12 * dot(q, e2)) / det : 0.0;
    b2 = det != 0 ? (d11 * dot(q, e2) - d12 * dot(q, e1)) / det : 0.0;
}

// A hit's shadow ray toward one light: from `origin` along `dir`, t in (tnear, tfar).
struct ShadowRay {
    bool needed = false;  // false: the light adds nothing here (behind the shading normal) or needs no ray (ambient)
    bool always_lit = false;
    Vec3 origin, dir;
    float tnear = 0, tfar = 0;
};

// Where the shadow rays of a surface point xw (normal nw) leave: `start` (xw, or its terminator
// point on a smooth mesh) off the surface by more than float32 rounding of the hit.
inline Vec3 shadow_ray_origin(const Settings& s, int m, const Vec3& xw, const Vec3& nw, const Vec3& start) {
    const double scale = std::max({std::fabs(xw.x), std::fabs(xw.y), std::fabs(xw.z)});
    return start + (s.ray_eps(m) + kFloatOffset * scale) * nw;
}

// The shadow ray of a hit on mesh m at world point xw with geometric normal
// nw (facing the camera) and shading normal ns_w; `start` is where it starts
// before the offset (the hit, or its terminator point on a smooth mesh).
// Off the surface by more than float32 rounding of the hit. Where the shading
// normal faces the light but the flat face does not (a smooth mesh's shadow
// terminator), the ray starts past its own face's plane, so that the face
// cannot shadow itself.
inline ShadowRay shadow_ray(const Settings& s, const ParamSet& p, int m, int l, const Vec3& xw, const Vec3& nw,
                            const Vec3& ns_w, const Vec3& start) {
    ShadowRay r;
    const LightKind kind = s.light_kind[l];
    if (kind == LightKind::Ambient) {
        r.always_lit = true;
        return r;
    }
    const Vec3 vec = p.light_v(l);
    const Vec3 to_light = kind == LightKind::Point ? vec - xw : -vec;
    if (!(dot(ns_w, to_light) > 0)) return r;
    r.origin = shadow_ray_origin(s, m, xw, nw, start);
    shadow_ray_to(kind, vec, r.origin, r.dir, r.tfar, kShadowRayEnd);
    r.needed = true;
    if (dot(nw, to_light) > 0) return r;
    // the flat face looks away from the light, its smooth normal toward it: start past the face's plane
    const double facing = dot(nw, r.dir), above = dot(nw, r.origin - xw);
    if (!(facing < 0)) return r;
    r.tnear = static_cast<float>(above / -facing * (1.0 + 1e-3) + 1e-7);
    r.needed = r.tnear < r.tfar;
    return r;
}

// The shading normal (world) of a hit record on mesh m, and where its shadow rays start (world).
inline void shading_frame(const MeshBVH& mesh, const MeshLook& look, const HitRecord& rec, const Mat3& R,
                          const Vec3& pivot, const Vec3& t, const Vec3& xw, const Vec3& nw, Vec3& ns_w, Vec3& start) {
    ns_w = nw;
    start = xw;
    if (!look.smooth()) return;
    double n[3];
    corner_lerp(look.corner_normal, 3, rec.face, rec.b1, rec.b2, n);
    Vec3 ns{n[0], n[1], n[2]};
    const double len = length(ns);
    if (!(len > 0)) return;
    ns = (1.0 / len) * ns;
    if (dot(ns, rec.n_rest) < 0) ns = -ns;
    ns_w = mul(R, ns);
    const uint32_t* fv = mesh.face(rec.face);
    const Vec3 corners[3] = {mesh.vertex(fv[0]), mesh.vertex(fv[1]), mesh.vertex(fv[2])};
    const Vec3 q = terminator_point(rec.x_rest, corners, look.corner_normal, rec.face, rec.b1, rec.b2, rec.n_rest);
    start = mul(R, q - pivot) + pivot + t;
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

// Bit l set when light l reaches the hit (as in the camera samples).
inline uint64_t light_visibility(const TopLevel& top, const Settings& s, const ParamSet& p, const MeshLook& look,
                                 const HitRecord& rec, const Vec3& xw, const Vec3& nw) {
    const int m = rec.mesh;
    const Vec3 pivot = ParamSet::load_vec(&s.pivots[3 * m]);
    Vec3 ns_w, start;
    shading_frame(top.mesh(m), look, rec, p.mesh_R(m), pivot, p.mesh_t(m), xw, nw, ns_w, start);
    uint64_t bits = 0;
    for (int l = 0; l < p.num_lights; ++l) {
        const ShadowRay r = shadow_ray(s, p, m, l, xw, nw, ns_w, start);
        if (r.always_lit) bits |= uint64_t{1} << l;
        if (!r.needed) continue;
        RTCIntersectContext ctx;
        rtcInitIntersectContext(&ctx);
        RTCRay ray = single_ray(r.origin, r.dir, r.tnear, r.tfar);
        rtcOccluded1(top.scene(), &ctx, &ray);
        if (ray.tfar >= 0) bits |= uint64_t{1} << l;
    }
    return bits;
}

}  // namespace tigd
