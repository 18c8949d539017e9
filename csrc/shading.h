// Lambertian shading under point, directional and ambient lights (METHOD.md
// section 2), and its derivatives. A surface of albedo rho sends
//   L = rho * sum_l I_l V_l g_l
//   point        g = max(0, n.d) / (pi |d|^3),  d = p_l - x     (I: radiant intensity)
//   directional  g = max(0, -n.w) / pi,  w = unit direction of travel  (I: irradiance facing it)
//   ambient      g = 1, V = 1                                    (I: radiance of the environment)
// n is the shading normal (smooth or flat).
#pragma once
#include <cmath>

#include "linalg.h"
#include "params.h"

namespace tigd {

constexpr double kInvPi = 0.31830988618379067154;

struct LightTerm {
    double g = 0;                 // geometry term per unit intensity
    Vec3 dg_dx, dg_dn, dg_dvec;   // derivatives (vec: the light's position or direction)
};

// `rmin` bounds a point light's distance from below so that a light lying on
// a surface gives a large but finite value (the 1/d^3 singularity).
// kDerivatives false: g alone (what the image needs), from the same arithmetic.
template <bool kDerivatives = true>
inline LightTerm point_light_term(const Vec3& x, const Vec3& n, const Vec3& light_pos, double rmin) {
    LightTerm t;
    const Vec3 d = light_pos - x;
    const double nd = dot(n, d);
    if (!(nd > 0)) return t;
    const double r2 = dot(d, d);
    if (r2 > rmin * rmin) {
        const double ir = 1.0 / std::sqrt(r2);
        const double ir3 = kInvPi * ir * ir * ir;
        t.g = nd * ir3;
        if (!kDerivatives) return t;
        // dg/dd = n / r^3 - 3 (n.d) d / r^5, and dd/dx = -Id
        t.dg_dx = (3.0 * nd * ir3 * ir * ir) * d + (-ir3) * n;
        t.dg_dn = ir3 * d;
    } else {
        const double ir3 = kInvPi / (rmin * rmin * rmin);
        t.g = nd * ir3;
        if (!kDerivatives) return t;
        t.dg_dx = (-ir3) * n;
        t.dg_dn = ir3 * d;
    }
    t.dg_dvec = -t.dg_dx;
    return t;
}

template <bool kDerivatives = true>
inline LightTerm directional_light_term(const Vec3& n, const Vec3& direction) {
    LightTerm t;
    const double len = length(direction);
    if (!(len > 0)) return t;
    const Vec3 w = (1.0 / len) * direction;
    const double c = -dot(n, w);
    if (!(c > 0)) return t;
    t.g = kInvPi * c;
    if (!kDerivatives) return t;
    t.dg_dn = (-kInvPi) * w;
    t.dg_dvec = (-kInvPi / len) * (n - dot(n, w) * w);  // d(-n.w)/d direction
    return t;
}

template <bool kDerivatives = true>
inline LightTerm light_term(LightKind kind, const Vec3& x, const Vec3& n, const Vec3& vec, double rmin) {
    switch (kind) {
        case LightKind::Point: return point_light_term<kDerivatives>(x, n, vec, rmin);
        case LightKind::Directional: return directional_light_term<kDerivatives>(n, vec);
        default: {
            LightTerm t;
            t.g = 1.0;
            return t;
        }
    }
}

// The geometry term alone: the image does not need its derivatives.
inline double light_value(LightKind kind, const Vec3& x, const Vec3& n, const Vec3& vec, double rmin) {
    return light_term<false>(kind, x, n, vec, rmin).g;
}

// Where a shadow ray from x goes to reach light l: toward `dir` for t in (0, tfar).
inline void shadow_ray_to(LightKind kind, const Vec3& vec, const Vec3& origin, Vec3& dir, float& tfar,
                          float end_of_segment) {
    if (kind == LightKind::Point) {
        dir = vec - origin;
        tfar = end_of_segment;
    } else {  // directional: back against the direction of travel, to infinity
        dir = -vec;
        tfar = INFINITY;
    }
}

}  // namespace tigd
