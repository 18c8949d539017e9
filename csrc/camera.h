// Pinhole camera in the OpenCV convention (camera frame: x right, y down,
// z forward), so image y points down as METHOD.md asks. Holds ray generation,
// the projection pi, its Jacobian, and the projected-area Jacobian J_A.
#pragma once
#include <cmath>

#include "linalg.h"

namespace tigd {

struct Intrinsics {
    int width = 0, height = 0;
    double fx = 1, fy = 1, cx = 0, cy = 0;
};

// Direction (camera frame, unnormalised) of the ray through image point (u, v).
// Multiplied by 1 / f (a division a ray would bound the cost of ray generation).
inline Vec3 camera_ray_dir(const Intrinsics& k, double u, double v) {
    return {(u - k.cx) * (1.0 / k.fx), (v - k.cy) * (1.0 / k.fy), 1.0};
}

struct Projection {
    bool valid = false;     // false when the point is not in front of the camera
    double u = 0, v = 0;    // image position, pixels
    double du[3], dv[3];    // rows of d(u, v) / d x_cam
    Vec3 dlogJ_dx, dlogJ_dn;  // derivatives of log J_A, J_A = fx fy |n.x| / z^3
    bool grazing = false;   // |cos| below the clamp: J_A uses the clamped cosine
};

// `grazing_cos`: |cos| between view ray and surface below which J_A is
// clamped; its log-derivative grows like 1/cos at grazing angles (the bias
// is measured in tests/test_extremes.py and documented in the README).
// With `derivatives` false only (valid, u, v) are set: what the image alone needs.
inline Projection project(const Intrinsics& k, const Vec3& xc, const Vec3& nc, double grazing_cos,
                          bool derivatives = true) {
    Projection p;
    const double z = xc.z;
    if (!(z > 0)) return p;
    p.valid = true;
    const double iz = 1.0 / z;
    p.u = k.fx * xc.x * iz + k.cx;
    p.v = k.fy * xc.y * iz + k.cy;
    if (!derivatives) return p;
    p.du[0] = k.fx * iz; p.du[1] = 0; p.du[2] = -k.fx * xc.x * iz * iz;
    p.dv[0] = 0; p.dv[1] = k.fy * iz; p.dv[2] = -k.fy * xc.y * iz * iz;

    const double nx = dot(nc, xc);
    const double r2 = dot(xc, xc);
    const Vec3 dz{0, 0, -3.0 * iz};
    p.grazing = nx * nx < grazing_cos * grazing_cos * r2;
    if (!p.grazing) {
        p.dlogJ_dx = (1.0 / nx) * nc + dz;
        p.dlogJ_dn = (1.0 / nx) * xc;
    } else {  // clamped: J uses grazing_cos |x| in place of |n.x|, independent of n
        p.dlogJ_dx = (1.0 / r2) * xc + dz;
        p.dlogJ_dn = Vec3{};
    }
    return p;
}

// log J_A at a projected point (only needed where the pose differs from the
// traced one; at the traced pose J_A / J_A0 = 1 exactly).
inline double log_area_jacobian(const Intrinsics& k, const Vec3& xc, const Vec3& nc, const Projection& p,
                                double grazing_cos) {
    const double q = p.grazing ? grazing_cos * length(xc) : std::fabs(dot(nc, xc));
    return std::log(k.fx * k.fy * q) - 3.0 * std::log(xc.z);
}

}  // namespace tigd
