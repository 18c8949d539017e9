// Lambertian point-light shading (METHOD.md section 2) and its derivatives:
//   L = sum_l (rho / pi) I_l V_l g_l,   g_l = max(0, n.d) / |d|^3,  d = p_l - x.
#pragma once
#include <cmath>

#include "linalg.h"

namespace tigd {

struct LightTerm {
    double g = 0;        // geometry term
    Vec3 dg_dx, dg_dn;   // derivatives; dg/dp_l = -dg/dx
};

// `rmin` bounds |d| from below so that a light lying on a surface gives a
// large but finite value (the 1/d^3 singularity).
inline LightTerm point_light_term(const Vec3& x, const Vec3& n, const Vec3& light_pos, double rmin) {
    LightTerm t;
    const Vec3 d = light_pos - x;
    const double nd = dot(n, d);
    if (!(nd > 0)) return t;
    const double r2 = dot(d, d);
    if (r2 > rmin * rmin) {
        const double ir = 1.0 / std::sqrt(r2);
        const double ir3 = ir * ir * ir;
        t.g = nd * ir3;
        // dg/dd = n / r^3 - 3 (n.d) d / r^5, and dd/dx = -Id
        t.dg_dx = (3.0 * nd * ir3 * ir * ir) * d + (-ir3) * n;
        t.dg_dn = ir3 * d;
    } else {
        const double ir3 = 1.0 / (rmin * rmin * rmin);
        t.g = nd * ir3;
        t.dg_dx = (-ir3) * n;
        t.dg_dn = ir3 * d;
    }
    return t;
}

}  // namespace tigd
