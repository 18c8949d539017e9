// How a point attached to a mesh moves with the parameters, in both modes:
//   world     x_w = R_m y + pivot_m + t_m        (y = x_rest - pivot_m)
//   camera    x_c = R_c^T (x_w - t_c)            (R_c, t_c: the pose of view v)
// Forward mode turns a parameter tangent into the point's velocity; reverse
// mode turns a "force" (d scalar / d x) into parameter gradients. Interior
// samples and boundary-edge points share these.
#pragma once
#include "linalg.h"
#include "params.h"

namespace tigd {

struct PointMotion {
    Vec3 dxw, dnw;  // world velocity of the point and of its normal
    Vec3 dxc, dnc;  // the same in the camera frame (includes the camera's own motion)
};

inline Vec3 world_velocity(const ParamSet& d, int m, const Vec3& y) { return mul(d.mesh_R(m), y) + d.mesh_t(m); }

inline PointMotion point_motion(const ParamSet& p, const ParamSet& d, int view, int m, const Vec3& y,
                                const Vec3& n_rest, const Vec3& xw, const Vec3& nw) {
    PointMotion v;
    v.dxw = world_velocity(d, m, y);
    v.dnw = mul(d.mesh_R(m), n_rest);
    const Mat3 Rc = p.camera_R(view), dRc = d.camera_R(view);
    v.dxc = mul_t(dRc, xw - p.camera_t(view)) + mul_t(Rc, v.dxw - d.camera_t(view));
    v.dnc = mul_t(dRc, nw) + mul_t(Rc, v.dnw);
    return v;
}

// R[9 m ...] += a (outer) b
inline void add_outer_to(std::vector<double>& R, int m, const Vec3& a, const Vec3& b) {
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) R[9 * m + 3 * i + j] += a[i] * b[j];
}

// Reverse mode: out += the gradients of a scalar s whose derivatives with
// respect to the point are ds_dxw (world frame) and ds_dxc (camera frame of
// view v), and with respect to its normal ds_dnw and ds_dnc. `camera` false:
// the camera's own gradients are not wanted (Settings::scene_grad) and left alone.
inline void add_motion_gradient(const ParamSet& p, int view, int m, const Vec3& y, const Vec3& n_rest, const Vec3& xw,
                                const Vec3& nw, Vec3 ds_dxw, Vec3 ds_dnw, const Vec3& ds_dxc, const Vec3& ds_dnc,
                                ParamSet& out, bool camera = true) {
    const Mat3 Rc = p.camera_R(view);
    const Vec3 cam_dx = mul(Rc, ds_dxc);
    ds_dxw += cam_dx;
    ds_dnw += mul(Rc, ds_dnc);
    for (int i = 0; i < 3; ++i) out.t[3 * m + i] += ds_dxw[i];
    add_outer_to(out.R, m, ds_dxw, y);
    add_outer_to(out.R, m, ds_dnw, n_rest);
    if (!camera) return;
    const Vec3 rel = xw - p.camera_t(view);
    for (int i = 0; i < 3; ++i) {
        out.cam_t[3 * view + i] -= cam_dx[i];
        for (int j = 0; j < 3; ++j) out.cam_R[9 * view + 3 * i + j] += rel[i] * ds_dxc[j] + nw[i] * ds_dnc[j];
    }
}

// A point without a normal, pushed in the world frame and through the camera.
inline void add_point_gradient(const ParamSet& p, int view, int m, const Vec3& y, const Vec3& xw, const Vec3& ds_dxw,
                               const Vec3& ds_dxc, ParamSet& out) {
    add_motion_gradient(p, view, m, y, Vec3{}, xw, Vec3{}, ds_dxw, Vec3{}, ds_dxc, Vec3{}, out);
}

}  // namespace tigd
