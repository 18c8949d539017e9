// One sample of the estimator of METHOD.md sections 3 and 6, and its three modes:
//   primal   R_jc = w * W_j(pi(x)) * (A_c(x) - b_c) * J_A(x) / J_A(x0)
//   reverse  sum over pixels/channels of g_jc * dR_jc/dparams
//   forward  dR_jc along K tangents of the parameters at once
// A_c are the channels a render makes (rgb radiance, mask, depth, normal, uv).
// x moves rigidly with its mesh (and inversely with the camera); visibility
// and the surface coordinates (face, barycentrics: uv, colours, smooth
// normals) are held at their traced values. All formulas live here and in
// camera.h / shading.h / appearance.h; the integrator only decides where
// samples come from.
#pragma once
#include <algorithm>
#include <cmath>
#include <memory>
#include <new>
#include <vector>

#include "appearance.h"
#include "camera.h"
#include "embree_scene.h"
#include "filter.h"
#include "linalg.h"
#include "params.h"
#include "point_motion.h"
#include "shading.h"
#include "splat.h"

namespace tigd {

using MeshList = std::vector<std::shared_ptr<MeshBVH>>;

// Everything a sample is evaluated against: one batch element seen by one view.
struct SampleContext {
    const Settings& s;
    const ParamSet& p;
    const Appearance& look;
    const MeshList& meshes;
    int view;
    Intrinsics intr;
    Mat3 Rc;
    Vec3 tc;
    SampleContext(const Settings& s_, const ParamSet& p_, const Appearance& look_, const MeshList& meshes_, int view_)
        : s(s_), p(p_), look(look_), meshes(meshes_), view(view_), intr(p_.intrinsics(view_, s_.width, s_.height)),
          Rc(p_.camera_R(view_)), tc(p_.camera_t(view_)) {}
    double background(int c) const { return c < 3 && s.channels.rgb == 0 ? p.background[c] : 0.0; }
};

// What tracing a sample computed at the trace pose (integrator.cpp's packets),
// so that the image's evaluation does not compute it again.
struct Traced {
    Vec3 xw, nw, ns_w;  // world point, geometric normal, shading normal (for its shadow rays)
    double uv[2];       // meshes with uv: the sample's uv
    TexelTaps taps;     // textured meshes: its texel taps (computed for their prefetch)
};

// A traced sample placed at the parameters being evaluated.
struct SampleEval {
    bool valid = false;
    Vec3 y;         // x_rest - pivot
    Vec3 xw, nw;    // world point and geometric normal
    Vec3 xc, nc;    // camera frame
    Vec3 ns_rest, ns_w;  // shading normal (smooth or the geometric one), facing the camera
    Projection proj;
    double jr = 0;  // J_A / J_A at trace time
    double base[3] = {1, 1, 1};  // texture, vertex or face colour (1 without)
    double S[3] = {0, 0, 0};     // sum over the visible lights of I_l g_l: radiance = albedo * base * S
    double uv[2] = {0, 0};
    double value[Channels::kMax];  // the render's channels, filled by evaluate_sample (not zeroed: hot path)
    // With derivatives: the visible lights' terms among the first kKeptLights, so that the
    // reverse and forward modes do not evaluate them again (light_term below).
    static constexpr int kKeptLights = 4;
    bool lights_kept = false;
    union KeptLight {  // left uninitialised (the image alone never fills it: hot path)
        LightTerm t;
        KeptLight() {}
    } light[kKeptLights];
};

// Light l's term at an evaluated sample (l visible from it).
inline LightTerm light_term(const SampleEval& e, const SampleContext& c, int m, int l) {
    if (e.lights_kept && l < SampleEval::kKeptLights) return e.light[l].t;
    return light_term(c.s.light_kind[l], e.xw, e.ns_w, c.p.light_v(l), c.s.light_rmin(m));
}

inline double albedo_of(const SampleContext& c, int m, int ch) { return c.p.albedo[3 * m + ch]; }

// `at_trace_pose`: p is the pose the sample was traced at (render), so
// J_A / J_A0 = 1 without computing either. `derivatives` false: the image
// alone will be made (no projection Jacobian, no area-term derivatives).
// `traced`: what tracing just computed of the sample (at the trace pose), so
// that it is not computed again.
// Writes into `e` (a run of them is kept by GradientRun: no copy), which aliases no
// argument (as a returned value would not: the compiler keeps its fields in registers).
inline void evaluate_sample(SampleEval& __restrict e, const HitRecord& r, const SampleContext& c, bool at_trace_pose,
                            bool derivatives = true, const Traced* traced = nullptr) {
    new (&e) SampleEval;  // default-initialised, like a local: the hot arrays are left unset
    const Settings& s = c.s;
    const int m = r.mesh;
    const MeshLook& look = c.look.of(m);
    const Vec3 pivot = ParamSet::load_vec(&s.pivots[3 * m]);
    e.y = r.x_rest - pivot;
    if (traced) {
        e.xw = traced->xw;
        e.nw = traced->nw;
    } else {
        const Mat3 R = c.p.mesh_R(m);
        e.xw = mul(R, e.y) + pivot + c.p.mesh_t(m);
        e.nw = mul(R, r.n_rest);
    }
    e.xc = mul_t(c.Rc, e.xw - c.tc);
    if (derivatives || !at_trace_pose) e.nc = mul_t(c.Rc, e.nw);  // the image at the trace pose needs no nc
    e.proj = project(c.intr, e.xc, e.nc, s.grazing_cos, derivatives || !at_trace_pose);
    if (!e.proj.valid) return;
    e.jr = at_trace_pose ? 1.0 : std::exp(log_area_jacobian(c.intr, e.xc, e.nc, e.proj, s.grazing_cos) - r.logJ0);
    if (!std::isfinite(e.jr)) return;
    e.valid = true;
    e.ns_rest = r.n_rest;
    if (traced && !derivatives) {
        e.ns_w = traced->ns_w;  // ns_rest stays geometric: only derivatives use it
    } else {
        if (look.smooth()) {
            double n[3];
            corner_lerp(look.corner_normal, 3, r.face, r.b1, r.b2, n);
            Vec3 ns{n[0], n[1], n[2]};
            const double len = length(ns);
            if (len > 0) {
                ns = (1.0 / len) * ns;
                e.ns_rest = dot(ns, r.n_rest) < 0 ? -ns : ns;  // two-sided, like the geometric normal
            }
        }
        e.ns_w = look.smooth() ? mul(c.p.mesh_R(m), e.ns_rest) : e.nw;
    }
    if (look.corner_uv) {
        if (traced) {
            e.uv[0] = traced->uv[0];
            e.uv[1] = traced->uv[1];
        } else {
            corner_lerp(look.corner_uv, 2, r.face, r.b1, r.b2, e.uv);
        }
    }
    if (look.textured()) {
        TexelTaps own;
        const TexelTaps& t = traced ? traced->taps : (own = texel_taps(look, e.uv[0], e.uv[1]));
        look.texel_sum(t, e.base);
    } else if (look.vertex_color) {
        const uint32_t* fv = c.meshes[m]->face(r.face);
        const double b[3] = {1.0 - r.b1 - r.b2, r.b1, r.b2};
        for (int ch = 0; ch < 3; ++ch)
            e.base[ch] = b[0] * look.vertex_color[3 * fv[0] + ch] + b[1] * look.vertex_color[3 * fv[1] + ch] +
                         b[2] * look.vertex_color[3 * fv[2] + ch];
    } else if (look.face_color) {
        for (int ch = 0; ch < 3; ++ch) e.base[ch] = look.face_color[3 * static_cast<size_t>(r.face) + ch];
    }
    const Channels& chn = s.channels;
    if (chn.rgb >= 0) {
        e.lights_kept = derivatives;
        for (int l = 0; l < c.p.num_lights; ++l) {
            if (!((r.visible >> l) & 1u)) continue;
            double g;
            if (derivatives && l < SampleEval::kKeptLights) {  // the same arithmetic for g as light_value
                e.light[l].t = light_term(s.light_kind[l], e.xw, e.ns_w, c.p.light_v(l), s.light_rmin(m));
                g = e.light[l].t.g;
            } else {
                g = light_value(s.light_kind[l], e.xw, e.ns_w, c.p.light_v(l), s.light_rmin(m));
            }
            for (int ch = 0; ch < 3; ++ch) e.S[ch] += c.p.light_I[3 * l + ch] * g;
        }
        for (int ch = 0; ch < 3; ++ch) e.value[chn.rgb + ch] = albedo_of(c, m, ch) * e.base[ch] * e.S[ch];
    }
    if (chn.mask >= 0) e.value[chn.mask] = 1.0;
    if (chn.depth >= 0) e.value[chn.depth] = e.xc.z;
    if (chn.normal >= 0)
        for (int k = 0; k < 3; ++k) e.value[chn.normal + k] = e.ns_w[k];
    if (chn.uv >= 0)
        for (int k = 0; k < 2; ++k) e.value[chn.uv + k] = e.uv[k];
}

inline SampleEval evaluate_sample(const HitRecord& r, const SampleContext& c, bool at_trace_pose,
                                  bool derivatives = true, const Traced* traced = nullptr) {
    SampleEval e;
    evaluate_sample(e, r, c, at_trace_pose, derivatives, traced);
    return e;
}

// The forward splat: W_j (value_c - b_c) J_A / J_A0 / spp into the pixels the
// filter reaches, through the tiles that sum a pixel's samples (flushed by the caller).
inline void splat_primal(const SampleEval& e, const SampleContext& c, double weight, PixelTiles& tiles,
                         const ImageView& img) {
    if (!e.valid) return;
    double value[Channels::kMax];
    const double k = weight * e.jr;
    for (int ch = 0; ch < img.stride; ++ch) value[ch] = k * (e.value[ch] - c.background(ch));
    tiles.add(e.proj.u, e.proj.v, value, img);
}

// Gradients of the arrays behind textures and vertex colours: one band's
// contributions in sample order, added to the dense buffers in band order
// (deterministic on any thread count). target = 2 * mesh + (0 texture, 1 vertex colours).
struct SparseGrad {
    struct Entry {
        uint32_t target, index;
        double v[3];
    };
    std::vector<Entry> entries;
    void add(uint32_t target, uint32_t index, const double v[3]) { entries.push_back({target, index, {v[0], v[1], v[2]}}); }
};

// Reverse mode: out += d/dparams of sum_j,c grad_img[j,c] * R_j,c for this
// sample, given what it sees of grad_img (g: gather() with slopes, done for a
// run of samples by GradientRun); texel and vertex colour gradients go to
// `sparse`. Callers skip the samples of meshes that Settings::wants_grad rules
// out before evaluating them (a static wall).
inline void accumulate_gradient(const SampleEval& e, const HitRecord& r, const SampleContext& c, double weight,
                                const Gathered& g, ParamSet& out, SparseGrad* sparse) {
    if (!e.valid) return;
    const Settings& s = c.s;
    const Channels& chn = s.channels;
    const int C = chn.count, m = r.mesh, v = c.view;
    const double k = weight * e.jr;
    double A[Channels::kMax], total = 0, ds_du = 0, ds_dv = 0;  // A_c = d s / d value_c
    for (int ch = 0; ch < C; ++ch) {
        const double vmb = e.value[ch] - c.background(ch);
        A[ch] = k * g.G[ch];
        total += A[ch] * vmb;
        ds_du += k * g.Gu[ch] * vmb;
        ds_dv += k * g.Gv[ch] * vmb;
    }
    // the scene's own gradients (camera, lights, background) only where wanted: in a pose fit
    // they are a third of the sums a sample adds to
    const bool scene = s.scene_grad;
    if (chn.rgb == 0 && scene)
        for (int ch = 0; ch < 3; ++ch) out.background[ch] -= A[ch];  // the image is b + sum W (L - b)
    if (total == 0 && ds_du == 0 && ds_dv == 0) {
        bool any = false;
        for (int ch = 0; ch < C; ++ch) any |= A[ch] != 0;
        if (!any) return;
    }
    const Projection& pr = e.proj;
    // filter motion (through d pi / d x) and area change (through d log J_A)
    Vec3 ds_dxc{ds_du * pr.du[0] + ds_dv * pr.dv[0], ds_du * pr.du[1] + ds_dv * pr.dv[1],
                ds_du * pr.du[2] + ds_dv * pr.dv[2]};
    ds_dxc += total * pr.dlogJ_dx;
    const Vec3 ds_dnc = total * pr.dlogJ_dn;
    // intrinsics: u = fx x/z + cx, v = fy y/z + cy, J_A ~ fx fy
    if (scene) {
        const double iz = 1.0 / e.xc.z;
        out.intr[4 * v + 0] += ds_du * e.xc.x * iz + total / c.intr.fx;
        out.intr[4 * v + 1] += ds_dv * e.xc.y * iz + total / c.intr.fy;
        out.intr[4 * v + 2] += ds_du;
        out.intr[4 * v + 3] += ds_dv;
    }
    Vec3 ds_dxw, ds_dns;
    if (chn.depth >= 0) ds_dxc.z += A[chn.depth];
    if (chn.normal >= 0) ds_dns += Vec3{A[chn.normal], A[chn.normal + 1], A[chn.normal + 2]};
    if (chn.rgb == 0) {
        const MeshLook& look = c.look.of(m);
        double rho[3];
        for (int ch = 0; ch < 3; ++ch) rho[ch] = albedo_of(c, m, ch) * e.base[ch];
        for (int l = 0; l < c.p.num_lights; ++l) {
            if (!((r.visible >> l) & 1u)) continue;
            const LightTerm lt = light_term(e, c, m, l);
            if (lt.g == 0) continue;
            double kl = 0;
            for (int ch = 0; ch < 3; ++ch) kl += A[ch] * rho[ch] * c.p.light_I[3 * l + ch];
            ds_dxw += kl * lt.dg_dx;
            ds_dns += kl * lt.dg_dn;
            if (!scene) continue;
            for (int ch = 0; ch < 3; ++ch) out.light_I[3 * l + ch] += A[ch] * rho[ch] * lt.g;
            for (int i = 0; i < 3; ++i) out.light_vec[3 * l + i] += kl * lt.dg_dvec[i];
        }
        for (int ch = 0; ch < 3; ++ch) out.albedo[3 * m + ch] += A[ch] * e.base[ch] * e.S[ch];
        if (sparse && look.textured() && look.grad_texture) {
            const TexelTaps t = texel_taps(look, e.uv[0], e.uv[1]);
            for (int q = 0; q < t.count; ++q) {
                double d[3];
                for (int ch = 0; ch < 3; ++ch) d[ch] = A[ch] * albedo_of(c, m, ch) * e.S[ch] * t.w[q];
                sparse->add(2 * m, t.index[q], d);
            }
        } else if (sparse && look.vertex_color && look.grad_vertex_color) {
            const uint32_t* fv = c.meshes[m]->face(r.face);
            const double b[3] = {1.0 - r.b1 - r.b2, r.b1, r.b2};
            for (int q = 0; q < 3; ++q) {
                double d[3];
                for (int ch = 0; ch < 3; ++ch) d[ch] = A[ch] * albedo_of(c, m, ch) * e.S[ch] * b[q];
                sparse->add(2 * m + 1, fv[q], d);
            }
        }
    }
    add_motion_gradient(c.p, v, m, e.y, r.n_rest, e.xw, e.nw, ds_dxw, Vec3{}, ds_dxc, ds_dnc, out, scene);
    add_outer_to(out.R, m, ds_dns, e.ns_rest);  // the shading normal turns with the mesh
}

// The reverse mode over a stream of samples. A pixel's samples come in runs
// (16 to a packet at spp >= 16, see Integrator::for_each_packet); a run is
// evaluated, its gathers done together (gather_run: taps in SIMD lanes, the
// pixel's window of grad_img read once), and then accumulated in sample order,
// so the sums do not depend on the thread count. Call finish() at the end.
class GradientRun {
  public:
    static constexpr int kRun = kWindowRun;
    GradientRun(const SampleContext& c, bool at_trace_pose, double weight, const double* grad_img, ParamSet& out,
                SparseGrad* sparse)
        : c_(c), at_trace_pose_(at_trace_pose), weight_(weight), grad_(grad_img), out_(out), sparse_(sparse) {}

    void add(const HitRecord& r) {
        const int k = n_;
        SampleEval& e = eval_[k];
        evaluate_sample(e, r, c_, at_trace_pose_);
        // an invalid sample adds nothing, nor one that reaches no pixel (it sees no gradient)
        if (!e.valid || !within_images(e.proj.u) || !within_images(e.proj.v)) return;
        const int px = floor_int(e.proj.u), py = floor_int(e.proj.v);
        if (k && (px != px_ || py != py_)) {  // another pixel: the run so far first, then this one opens the next
            flush();
            eval_[0] = e;
        }
        px_ = px;
        py_ = py;
        rec_[n_++] = r;
        if (n_ == kRun) flush();
    }
    void finish() {
        if (n_) flush();
    }

  private:
    void flush() {
        const int n = n_, C = c_.s.channels.count, W = c_.s.width, H = c_.s.height;
        n_ = 0;
        alignas(64) double u[kRun], v[kRun], G[Channels::kMax][kRun], Gu[Channels::kMax][kRun],
            Gv[Channels::kMax][kRun];
        for (int i = 0; i < n; ++i) {
            u[i] = eval_[i].proj.u;
            v[i] = eval_[i].proj.v;
        }
        const Filter& f = c_.s.filter;
        if (n == 1) {  // a pixel's samples a packet apart (spp < 16): one footprint, as in the boundary terms
            const Gathered g = gather(Footprint(f, u[0], v[0]), grad_, W, H, C, true);
            accumulate_gradient(eval_[0], rec_[0], c_, weight_, g, out_, sparse_);
            return;
        }
        if (n <= 4) {  // four lanes
            if (C == 3) gather_run<4, 3>(f, px_, py_, u, v, n, grad_, W, H, C, G, Gu, Gv);
            else gather_run<4, 0>(f, px_, py_, u, v, n, grad_, W, H, C, G, Gu, Gv);
        } else {
            if (C == 3) gather_run<kRun, 3>(f, px_, py_, u, v, n, grad_, W, H, C, G, Gu, Gv);
            else gather_run<kRun, 0>(f, px_, py_, u, v, n, grad_, W, H, C, G, Gu, Gv);
        }
        for (int i = 0; i < n; ++i) {
            Gathered g;
            for (int ch = 0; ch < C; ++ch) {
                g.G[ch] = G[ch][i];
                g.Gu[ch] = Gu[ch][i];
                g.Gv[ch] = Gv[ch][i];
            }
            accumulate_gradient(eval_[i], rec_[i], c_, weight_, g, out_, sparse_);
        }
    }

    const SampleContext& c_;
    const bool at_trace_pose_;
    const double weight_;
    const double* grad_;
    ParamSet& out_;
    SparseGrad* sparse_;
    int n_ = 0, px_ = 0, py_ = 0;
    SampleEval eval_[kRun];
    HitRecord rec_[kRun];
};

// Tangents of the appearance arrays along one direction (null: not moving).
struct LookTangent {
    std::vector<const double*> texture, vertex_color;  // per mesh
};

// Forward mode: img (K * C values a pixel) += dR_jc along each of the K
// parameter tangents d[k] (and appearance tangents dl[k], may be null).
inline void splat_tangent(const SampleEval& e, const HitRecord& r, const SampleContext& c, const ParamSet* d,
                          const LookTangent* const* dl, int K, double weight, const ImageView& img) {
    if (!e.valid) return;
    const Settings& s = c.s;
    const Channels& chn = s.channels;
    const int C = chn.count, m = r.mesh, v = c.view;
    constexpr int kMaxK = 16;
    double du[kMaxK], dv[kMaxK], dlogJ[kMaxK], dval[kMaxK][Channels::kMax];
    const Projection& pr = e.proj;
    const double iz = 1.0 / e.xc.z;
    const MeshLook& look = c.look.of(m);
    double vmb[Channels::kMax];
    for (int ch = 0; ch < C; ++ch) vmb[ch] = e.value[ch] - c.background(ch);
    for (int k = 0; k < K; ++k) {
        const ParamSet& dk = d[k];
        const PointMotion mo = point_motion(c.p, dk, v, m, e.y, r.n_rest, e.xw, e.nw);
        const Vec3 &dxc = mo.dxc, &dnc = mo.dnc;
        const double* di = &dk.intr[4 * v];
        du[k] = pr.du[0] * dxc.x + pr.du[1] * dxc.y + pr.du[2] * dxc.z + di[0] * e.xc.x * iz + di[2];
        dv[k] = pr.dv[0] * dxc.x + pr.dv[1] * dxc.y + pr.dv[2] * dxc.z + di[1] * e.xc.y * iz + di[3];
        dlogJ[k] = dot(pr.dlogJ_dx, dxc) + dot(pr.dlogJ_dn, dnc) + di[0] / c.intr.fx + di[1] / c.intr.fy;
        for (int ch = 0; ch < C; ++ch) dval[k][ch] = 0;
        const Vec3 dns = mul(dk.mesh_R(m), e.ns_rest);
        if (chn.rgb == 0) {
            double dbase[3] = {0, 0, 0};
            const LookTangent* t = dl ? dl[k] : nullptr;
            if (t && look.textured() && t->texture[m]) {
                const TexelTaps tt = texel_taps(look, e.uv[0], e.uv[1]);
                for (int q = 0; q < tt.count; ++q)
                    for (int ch = 0; ch < 3; ++ch) dbase[ch] += tt.w[q] * t->texture[m][3 * tt.index[q] + ch];
            } else if (t && !look.textured() && look.vertex_color && t->vertex_color[m]) {
                const uint32_t* fv = c.meshes[m]->face(r.face);
                const double b[3] = {1.0 - r.b1 - r.b2, r.b1, r.b2};
                for (int q = 0; q < 3; ++q)
                    for (int ch = 0; ch < 3; ++ch) dbase[ch] += b[q] * t->vertex_color[m][3 * fv[q] + ch];
            }
            for (int l = 0; l < c.p.num_lights; ++l) {
                if (!((r.visible >> l) & 1u)) continue;
                const LightTerm lt = light_term(e, c, m, l);
                if (lt.g == 0) continue;
                const double dg = dot(lt.dg_dx, mo.dxw) + dot(lt.dg_dn, dns) + dot(lt.dg_dvec, dk.light_v(l));
                for (int ch = 0; ch < 3; ++ch) {
                    const double a = albedo_of(c, m, ch), I = c.p.light_I[3 * l + ch];
                    dval[k][ch] += (dk.albedo[3 * m + ch] * e.base[ch] + a * dbase[ch]) * I * lt.g +
                                   a * e.base[ch] * (dk.light_I[3 * l + ch] * lt.g + I * dg);
                }
            }
            for (int ch = 0; ch < 3; ++ch) dval[k][ch] -= dk.background[ch];
        }
        if (chn.depth >= 0) dval[k][chn.depth] = dxc.z;
        if (chn.normal >= 0)
            for (int q = 0; q < 3; ++q) dval[k][chn.normal + q] = dns[q];
    }
    // Each of a pixel's K * C values q = k C + ch gets its factors laid out at q, so that the loop
    // over a tap's values runs in SIMD lanes (over 3 channels of each k it barely did) with the
    // same arithmetic per value: K = 6 tangents, 18 values a tap.
    const int Q = K * C;
    alignas(64) double q_du[kMaxK * Channels::kMax], q_dv[kMaxK * Channels::kMax], q_vmb[kMaxK * Channels::kMax],
        q_dval[kMaxK * Channels::kMax], q_dlogJ[kMaxK * Channels::kMax];
    for (int k = 0; k < K; ++k)
        for (int ch = 0; ch < C; ++ch) {
            const int q = k * C + ch;
            q_du[q] = du[k];
            q_dv[q] = dv[k];
            q_vmb[q] = vmb[ch];
            q_dval[q] = dval[k][ch];
            q_dlogJ[q] = dlogJ[k];
        }
    const double kw = weight * e.jr;
    for_each_tap(Footprint(s.filter, pr.u, pr.v), img.row0, img.row1, img.width,
                 [&](int row, int col, double w, double wu, double wv) {
                     double* __restrict px = img.pixel(row, col);
                     for (int q = 0; q < Q; ++q) {
                         const double dw = wu * q_du[q] + wv * q_dv[q];
                         px[q] += kw * (dw * q_vmb[q] + w * q_dval[q] + w * q_vmb[q] * q_dlogJ[q]);
                     }
                 });
}

}  // namespace tigd
