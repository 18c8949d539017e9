// One sample of the estimator of METHOD.md section 3, and its three modes:
//   primal   R_j  = w * W_j(pi(x)) * (L(x) - b) * J_A(x) / J_A(x0)
//   reverse  sum over pixels/channels of g_j * dR_j/dparams
//   forward  dR_j along a tangent of the parameters
// x moves rigidly with its mesh (and inversely with the camera); visibility
// is held at its traced value. All formulas live here and in camera.h /
// shading.h; the integrator only decides where samples come from.
#pragma once
#include <cmath>

#include "camera.h"
#include "filter.h"
#include "linalg.h"
#include "params.h"
#include "point_motion.h"
#include "shading.h"

namespace tigd {

constexpr double kInvPi = 0.31830988618379067154;

// A traced sample placed at the parameters being evaluated.
struct SampleEval {
    bool valid = false;
    Vec3 y;       // x_rest - pivot
    Vec3 xw, nw;  // world
    Vec3 xc, nc;  // camera frame
    Projection proj;
    double jr = 0;  // J_A / J_A at trace time
    double L[3] = {0, 0, 0};
};

// `at_trace_pose`: p is the pose the sample was traced at (render), so
// J_A / J_A0 = 1 without computing either.
inline SampleEval evaluate_sample(const HitRecord& r, const Settings& s, const ParamSet& p, bool at_trace_pose) {
    SampleEval e;
    const int m = r.mesh;
    const Vec3 pivot = ParamSet::load_vec(&s.pivots[3 * m]);
    e.y = r.x_rest - pivot;
    e.xw = mul(p.mesh_R(m), e.y) + pivot + p.mesh_t(m);
    e.nw = mul(p.mesh_R(m), r.n_rest);
    const Mat3 Rc = p.camera_R();
    e.xc = mul_t(Rc, e.xw - p.camera_t());
    e.nc = mul_t(Rc, e.nw);
    e.proj = project(s.intr, e.xc, e.nc, s.grazing_cos);
    if (!e.proj.valid) return e;
    e.jr = at_trace_pose ? 1.0 : std::exp(log_area_jacobian(s.intr, e.xc, e.nc, e.proj, s.grazing_cos) - r.logJ0);
    if (!std::isfinite(e.jr)) return e;
    e.valid = true;
    for (int l = 0; l < p.num_lights; ++l) {
        if (!((r.visible >> l) & 1u)) continue;
        const double g = point_light_term(e.xw, e.nw, p.light_p(l), s.light_rmin(m)).g;
        for (int c = 0; c < 3; ++c) e.L[c] += p.albedo[3 * m + c] * kInvPi * p.light_I[3 * l + c] * g;
    }
    return e;
}

// Filter taps of a sample in both image axes.
struct Footprint {
    FilterTaps x, y;
    Footprint(const Filter& f, double u, double v) { x.compute(f, u); y.compute(f, v); }
    Footprint(const Filter& f, const Projection& p) : Footprint(f, p.u, p.v) {}
};

// Rows [row0, row1) of an RGB image of width `width` (a whole image, or the
// private strip of one band of samples).
struct ImageView {
    double* data;
    int width, row0, row1;
    double* pixel(int row, int col) const { return data + 3 * (static_cast<size_t>(row - row0) * width + col); }
};

// Calls f(row, col, w, dw/du, dw/dv) for every pixel of the footprint with
// row in [row0, row1) and col in [0, width).
template <class F>
inline void for_each_tap(const Footprint& fp, int row0, int row1, int width, F&& f) {
    for (int iy = 0; iy < fp.y.count; ++iy) {
        const int row = fp.y.first + iy;
        if (row < row0 || row >= row1) continue;
        for (int ix = 0; ix < fp.x.count; ++ix) {
            const int col = fp.x.first + ix;
            if (col < 0 || col >= width) continue;
            f(row, col, fp.y.w[iy] * fp.x.w[ix], fp.y.w[iy] * fp.x.dw[ix], fp.y.dw[iy] * fp.x.w[ix]);
        }
    }
}

// Adds W_j * value_c to every pixel j of `img` the filter reaches.
inline void splat_rgb(const Footprint& fp, const double value[3], const ImageView& img) {
    for_each_tap(fp, img.row0, img.row1, img.width, [&](int row, int col, double w, double, double) {
        double* px = img.pixel(row, col);
        for (int c = 0; c < 3; ++c) px[c] += w * value[c];
    });
}

inline void splat_primal(const SampleEval& e, const Settings& s, double weight, const ImageView& img) {
    if (!e.valid) return;
    double value[3];
    for (int c = 0; c < 3; ++c) value[c] = weight * e.jr * (e.L[c] - s.background[c]);
    splat_rgb(Footprint(s.filter, e.proj), value, img);
}

// Reverse mode: out += d/dparams of sum_j,c grad_img[j,c] * R_j,c for this sample.
inline void accumulate_gradient(const SampleEval& e, const HitRecord& r, const Settings& s, const ParamSet& p,
                                double weight, const double* grad_img, ParamSet& out) {
    if (!e.valid) return;
    const int W = s.intr.width, H = s.intr.height, m = r.mesh;
    const Footprint fp(s.filter, e.proj);
    // G_c = sum_j g_jc W_j and its derivative with respect to the image position
    double G[3] = {0, 0, 0}, Gu[3] = {0, 0, 0}, Gv[3] = {0, 0, 0};
    for_each_tap(fp, 0, H, W, [&](int row, int col, double w, double wu, double wv) {
        const double* g = grad_img + 3 * (static_cast<size_t>(row) * W + col);
        for (int c = 0; c < 3; ++c) { G[c] += g[c] * w; Gu[c] += g[c] * wu; Gv[c] += g[c] * wv; }
    });
    const double k = weight * e.jr;
    double A[3], total = 0, ds_du = 0, ds_dv = 0;  // A_c = d s / d L_c
    for (int c = 0; c < 3; ++c) {
        const double lmb = e.L[c] - s.background[c];
        A[c] = k * G[c];
        total += A[c] * lmb;
        ds_du += k * Gu[c] * lmb;
        ds_dv += k * Gv[c] * lmb;
    }
    if (total == 0 && ds_du == 0 && ds_dv == 0 && A[0] == 0 && A[1] == 0 && A[2] == 0) return;
    const Projection& pr = e.proj;
    // filter motion (through d pi / d x) and area change (through d log J_A)
    Vec3 ds_dxc{ds_du * pr.du[0] + ds_dv * pr.dv[0], ds_du * pr.du[1] + ds_dv * pr.dv[1],
                ds_du * pr.du[2] + ds_dv * pr.dv[2]};
    ds_dxc += total * pr.dlogJ_dx;
    const Vec3 ds_dnc = total * pr.dlogJ_dn;
    // shading motion
    Vec3 ds_dxw, ds_dnw;
    for (int l = 0; l < p.num_lights; ++l) {
        if (!((r.visible >> l) & 1u)) continue;
        const LightTerm lt = point_light_term(e.xw, e.nw, p.light_p(l), s.light_rmin(m));
        if (lt.g == 0) continue;
        double kl = 0;
        for (int c = 0; c < 3; ++c) {
            const double a = p.albedo[3 * m + c], I = p.light_I[3 * l + c];
            kl += A[c] * a * kInvPi * I;
            out.light_I[3 * l + c] += A[c] * a * kInvPi * lt.g;
            out.albedo[3 * m + c] += A[c] * kInvPi * I * lt.g;
        }
        ds_dxw += kl * lt.dg_dx;
        ds_dnw += kl * lt.dg_dn;
        for (int i = 0; i < 3; ++i) out.light_pos[3 * l + i] -= kl * lt.dg_dx[i];
    }
    add_motion_gradient(p, m, e.y, r.n_rest, e.xw, e.nw, ds_dxw, ds_dnw, ds_dxc, ds_dnc, out);
}

// Forward mode: img += dR_j along the parameter tangent `d`.
inline void splat_tangent(const SampleEval& e, const HitRecord& r, const Settings& s, const ParamSet& p,
                          const ParamSet& d, double weight, const ImageView& img) {
    if (!e.valid) return;
    const int m = r.mesh;
    const PointMotion mo = point_motion(p, d, m, e.y, r.n_rest, e.xw, e.nw);
    const Vec3 &dxw = mo.dxw, &dnw = mo.dnw, &dxc = mo.dxc, &dnc = mo.dnc;
    const Projection& pr = e.proj;
    const double du = pr.du[0] * dxc.x + pr.du[1] * dxc.y + pr.du[2] * dxc.z;
    const double dv = pr.dv[0] * dxc.x + pr.dv[1] * dxc.y + pr.dv[2] * dxc.z;
    const double dlogJ = dot(pr.dlogJ_dx, dxc) + dot(pr.dlogJ_dn, dnc);
    double dL[3] = {0, 0, 0};
    for (int l = 0; l < p.num_lights; ++l) {
        if (!((r.visible >> l) & 1u)) continue;
        const LightTerm lt = point_light_term(e.xw, e.nw, p.light_p(l), s.light_rmin(m));
        if (lt.g == 0) continue;
        const double dg = dot(lt.dg_dx, dxw - d.light_p(l)) + dot(lt.dg_dn, dnw);
        for (int c = 0; c < 3; ++c) {
            const double a = p.albedo[3 * m + c], I = p.light_I[3 * l + c];
            dL[c] += kInvPi * (d.albedo[3 * m + c] * I * lt.g + a * d.light_I[3 * l + c] * lt.g + a * I * dg);
        }
    }
    const Footprint fp(s.filter, pr);
    const double k = weight * e.jr;
    for_each_tap(fp, img.row0, img.row1, img.width, [&](int row, int col, double w, double wu, double wv) {
        const double dw = wu * du + wv * dv;
        double* px = img.pixel(row, col);
        for (int c = 0; c < 3; ++c) {
            const double lmb = e.L[c] - s.background[c];
            px[c] += k * (dw * lmb + w * dL[c] + w * lmb * dlogJ);
        }
    });
}

}  // namespace tigd
