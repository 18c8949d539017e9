#include "boundary_terms.h"

#include <algorithm>
#include <cmath>

#include "hit_record.h"
#include "point_motion.h"
#include "sample_eval.h"
#include "sampler.h"

namespace tigd {

namespace {
constexpr double kOutsidePx = 1e-3;     // image offset of the ray that finds B just outside a silhouette
constexpr double kOutsideAngle = 1e-5;  // angular offset of the light ray that passes just outside an occluder
constexpr double kDepthTol = 1e-3;      // relative gap within which a surface does not hide an edge point
constexpr int64_t kMaxSamples = int64_t{1} << 24;
// Shadow samples per unit of budget (the occluder edges' projected length times
// edge_spp): a third or less of them reach a receiver visible from the camera,
// and the shadow term is often the larger one (tests/test_boundary_terms.py).
constexpr double kShadowOversampling = 4.0;
constexpr int64_t kBatch = int64_t{1} << 16;  // samples traced, used and dropped at a time: memory stays bounded
constexpr int kChunk = 256;
constexpr uint64_t kPrimaryStream = 0x9C6E8F1D2A3B4C5Dull, kShadowStream = 0x1F2E3D4C5B6A7988ull;

// An edge as a sampling candidate; `weight` is its share of the samples.
struct Candidate {
    int mesh = 0, light = -1;
    int64_t edge = 0;
    uint32_t inside_face = 0;  // the face on the covered side of the edge
    Vec3 a, b;                 // rest frame (primary: clipped to z >= znear)
    double za = 1, zb = 1;     // camera depths of a and b (primary)
    double ua[2] = {0, 0}, ub[2] = {0, 0};
    double s0 = 0, s1 = 1;     // image-linear parameter range within the filter's reach (primary)
    double weight = 0;         // primary: image length; shadow: angle subtended at the light
};

Vec3 pivot_of(const Settings& s, int m) { return ParamSet::load_vec(&s.pivots[3 * m]); }
Vec3 to_world(const Settings& s, const ParamSet& p, int m, const Vec3& x) {
    return mul(p.mesh_R(m), x - pivot_of(s, m)) + pivot_of(s, m) + p.mesh_t(m);
}
Vec3 to_rest(const Settings& s, const ParamSet& p, int m, const Vec3& xw) {
    return mul_t(p.mesh_R(m), xw - pivot_of(s, m) - p.mesh_t(m)) + pivot_of(s, m);
}

// The vertex of face f that is not on edge (v0, v1).
Vec3 third_vertex(const MeshBVH& mesh, uint32_t f, uint32_t v0, uint32_t v1) {
    const uint32_t* fv = mesh.face(f);
    for (int k = 0; k < 3; ++k)
        if (fv[k] != v0 && fv[k] != v1) return mesh.vertex(fv[k]);
    return mesh.vertex(fv[0]);
}

// Calls f(edge, inside_face) for the edges of `mesh` between a face that
// looks toward `eye` (rest frame) and one that does not, and for open
// boundary edges: the contour generators seen from the eye.
template <class F>
void for_each_contour_edge(const MeshBVH& mesh, const Vec3& eye, F&& f) {
    const MeshEdges& E = mesh.edges();
    std::vector<unsigned char> facing(static_cast<size_t>(mesh.num_faces()));
    for (int64_t i = 0; i < mesh.num_faces(); ++i) {
        const double* n = &E.face_normal[3 * i];
        const Vec3 to_eye = eye - mesh.vertex(mesh.face(static_cast<uint32_t>(i))[0]);
        facing[i] = n[0] * to_eye.x + n[1] * to_eye.y + n[2] * to_eye.z > 0;
    }
    for (int64_t e = 0; e < E.size(); ++e) {
        const int64_t f0 = E.face[2 * e], f1 = E.face[2 * e + 1];
        if (f1 == MeshEdges::kNonManifold) continue;
        if (f1 == MeshEdges::kNone) f(e, static_cast<uint32_t>(f0));
        else if (facing[f0] != facing[f1]) f(e, static_cast<uint32_t>(facing[f0] ? f0 : f1));
    }
}

// Liang-Barsky: the part [s0, s1] of a + s (b - a), s in [0, 1], inside [lo, hx] x [lo, hy].
bool clip_to_rect(const double a[2], const double b[2], double lo, double hx, double hy, double& s0, double& s1) {
    s0 = 0;
    s1 = 1;
    const double d[2] = {b[0] - a[0], b[1] - a[1]};
    const double lim[2][2] = {{lo, hx}, {lo, hy}};
    for (int k = 0; k < 2; ++k) {
        if (d[k] == 0) {
            if (a[k] < lim[k][0] || a[k] > lim[k][1]) return false;
            continue;
        }
        double t0 = (lim[k][0] - a[k]) / d[k], t1 = (lim[k][1] - a[k]) / d[k];
        if (t0 > t1) std::swap(t0, t1);
        s0 = std::max(s0, t0);
        s1 = std::min(s1, t1);
    }
    return s1 > s0;
}

// Stratified positions along the concatenated candidate weights: sample k
// falls in stratum k, at an offset keyed by (seed, stream, k).
struct Strata {
    std::vector<double> cum;  // running sum of the weights
    double total = 0;
    int64_t count = 0;

    Strata() = default;
    // `samples`: how many to draw (rounded up, at most kMaxSamples)
    Strata(const std::vector<Candidate>& c, double samples) {
        cum.reserve(c.size());
        for (const Candidate& x : c) cum.push_back(total += x.weight);
        const double n = std::ceil(samples);
        count = total > 0 && n > 0 && std::isfinite(n) ? static_cast<int64_t>(std::min<double>(n, kMaxSamples)) : 0;
    }
    // Which candidate sample k lands in, and where along it (in [0, 1)).
    size_t locate(int64_t k, uint64_t key, double& local) const {
        const double pos = (static_cast<double>(k) + to_unit(mix64(key ^ mix64(static_cast<uint64_t>(k))))) * total /
                           static_cast<double>(count);
        size_t i = static_cast<size_t>(std::upper_bound(cum.begin(), cum.end(), pos) - cum.begin());
        i = std::min(i, cum.size() - 1);
        const double before = i ? cum[i - 1] : 0.0, w = cum[i] - before;
        local = w > 0 ? std::min(std::max((pos - before) / w, 0.0), 1.0) : 0.5;
        return i;
    }
};

}  // namespace

// The sampling plan of one term: its candidate edges and their strata.
struct EdgePlan {
    std::vector<Candidate> cands;
    Strata strata;
    double weight = 0;  // primary: image arc length per sample
    uint64_t key = 0;
};

namespace {
// Runs make(k, out) for samples [k0, k1) in parallel; the results come back in sample order.
template <class T, class Make>
std::vector<T> sample_in_parallel(int64_t k0, int64_t k1, int threads, const Poll& poll, Make&& make) {
    const int chunks = static_cast<int>((k1 - k0 + kChunk - 1) / kChunk);
    std::vector<std::vector<T>> parts(chunks);
    parallel_for(
        chunks, threads,
        [&](int c) {
            const int64_t end = std::min<int64_t>(k1, k0 + static_cast<int64_t>(c + 1) * kChunk);
            for (int64_t k = k0 + static_cast<int64_t>(c) * kChunk; k < end; ++k) {
                T out;
                if (make(k, out)) parts[c].push_back(out);
            }
        },
        poll);
    std::vector<T> all;
    for (auto& part : parts) all.insert(all.end(), part.begin(), part.end());
    return all;
}

// Samples [0, n) traced in batches of kBatch (in parallel), each batch handed
// to consume in sample order and dropped.
template <class T, class Make, class Consume>
void stream_samples(int64_t n, int threads, const Poll& poll, Make&& make, Consume&& consume) {
    for (int64_t k0 = 0; k0 < n; k0 += kBatch)
        for (const T& q : sample_in_parallel<T>(k0, std::min(n, k0 + kBatch), threads, poll, make)) consume(q);
}

// First hit along o + t dir beyond tnear that is not one of the faces of the
// edge being sampled (rounding can put the ray on them at grazing angles).
SingleHit hit_beyond_edge(const TopLevel& top, const Vec3& o, const Vec3& dir, double tnear, int mesh,
                          int64_t f0, int64_t f1) {
    SingleHit h;
    for (int tries = 0; tries < 4; ++tries) {
        h = first_hit(top, o, dir, tnear);
        const bool own = h.hit && static_cast<int>(h.mesh) == mesh &&
                         (static_cast<int64_t>(h.face) == f0 || static_cast<int64_t>(h.face) == f1);
        if (!own) return h;
        tnear = h.t * (1.0 + 1e-6) + 1e-30;
    }
    return SingleHit{};
}

// G_c = sum_j grad_image[j, c] W_j(u, v)
void gather(const Settings& s, const Footprint& fp, const double* grad_image, double G[3]) {
    const int W = s.intr.width;
    G[0] = G[1] = G[2] = 0;
    for_each_tap(fp, 0, s.intr.height, W, [&](int row, int col, double w, double, double) {
        const double* g = grad_image + 3 * (static_cast<size_t>(row) * W + col);
        for (int c = 0; c < 3; ++c) G[c] += g[c] * w;
    });
}

// The geometry of a shadow-edge sample at the current pose (see the header).
struct ShadowGeometry {
    bool ok = false;
    SampleEval rec;       // the receiver point
    Vec3 e_w, d, n;       // occluder edge point, light-to-edge vector, receiver normal (world)
    double s = 0, nd = 0; // y = p + s d on the receiver plane; nd = n.d
    Vec3 du_w, dv_w;      // rows of d(u, v) / d x_world at the receiver
    double t_img[2] = {0, 0};  // image tangent of the shadow edge per unit of the edge parameter
    double sign = 0;      // orients nu_lit (toward the shadow)
    double dL[3] = {0, 0, 0};
    Vec3 project_on_receiver(const Vec3& v) const { return v - (dot(n, v) / nd) * d; }  // along d
};

ShadowGeometry shadow_geometry(const ShadowEdgeSample& q, const Settings& s, const ParamSet& p) {
    ShadowGeometry g;
    g.rec = evaluate_sample(q.receiver, s, p, true);
    if (!g.rec.valid) return g;
    const Vec3 pl = p.light_p(q.light);
    g.e_w = to_world(s, p, q.occluder, q.e_rest);
    g.d = g.e_w - pl;
    g.n = g.rec.nw;
    g.nd = dot(g.n, g.d);
    const double dd = dot(g.d, g.d);
    if (g.nd == 0 || !(dd > 0)) return g;
    g.s = dot(g.rec.xw - pl, g.d) / dd;
    const Mat3 Rc = p.camera_R(), Ro = p.mesh_R(q.occluder);
    const Projection& pr = g.rec.proj;
    g.du_w = mul(Rc, Vec3{pr.du[0], pr.du[1], pr.du[2]});
    g.dv_w = mul(Rc, Vec3{pr.dv[0], pr.dv[1], pr.dv[2]});
    const Vec3 t3 = g.s * g.project_on_receiver(mul(Ro, q.edge_rest));
    const Vec3 m3 = g.s * g.project_on_receiver(mul(Ro, q.inward_rest));
    g.t_img[0] = dot(g.du_w, t3);
    g.t_img[1] = dot(g.dv_w, t3);
    const double cr = dot(g.du_w, m3) * g.t_img[1] - dot(g.dv_w, m3) * g.t_img[0];
    if (!(std::fabs(cr) > 0)) return g;
    g.sign = cr > 0 ? 1.0 : -1.0;
    const double lt = point_light_term(g.rec.xw, g.rec.nw, pl, s.light_rmin).g;
    const int R = q.receiver.mesh;
    for (int c = 0; c < 3; ++c) g.dL[c] = p.albedo[3 * R + c] * kInvPi * p.light_I[3 * q.light + c] * lt;
    g.ok = lt > 0;
    return g;
}
}  // namespace

BoundaryTerms::BoundaryTerms(const TopLevel& top, const Settings& s, const ParamSet& p, const Poll& poll)
    : top_(top), s_(s), p_(p), poll_(poll), primary_(new EdgePlan), shadow_(new EdgePlan) {
    if (s.edge_spp <= 0) return;
    if (s.primary_edges) plan_primary();
    if (s.shadow_edges && p.num_lights > 0) plan_shadows();
}

BoundaryTerms::~BoundaryTerms() = default;

void BoundaryTerms::plan_primary() {
    const TopLevel& top = top_;
    const Mat3 Rc = p_.camera_R();
    const Vec3 tc = p_.camera_t();
    const double znear = s_.ray_eps;
    const double r = s_.filter.radius, lo = 0.5 - r;
    const double hx = s_.intr.width - 0.5 + r, hy = s_.intr.height - 0.5 + r;
    std::vector<Candidate> cands;
    for (int m = 0; m < top.num_meshes(); ++m) {
        if (!Settings::selected(s_.primary_meshes, m)) continue;
        const MeshBVH& mesh = top.mesh(m);
        const MeshEdges& E = mesh.edges();
        for_each_contour_edge(mesh, to_rest(s_, p_, m, tc), [&](int64_t e, uint32_t inside) {
            Candidate c;
            c.mesh = m;
            c.edge = e;
            c.inside_face = inside;
            c.a = mesh.vertex(E.vertex[2 * e]);
            c.b = mesh.vertex(E.vertex[2 * e + 1]);
            const Vec3 xa = mul_t(Rc, to_world(s_, p_, m, c.a) - tc), xb = mul_t(Rc, to_world(s_, p_, m, c.b) - tc);
            if (xa.z < znear && xb.z < znear) return;
            const Vec3 ra = c.a, rb = c.b;  // clip the part behind the camera (the map to the rest frame is affine)
            if (xa.z < znear) c.a = ra + ((znear - xa.z) / (xb.z - xa.z)) * (rb - ra);
            if (xb.z < znear) c.b = ra + ((znear - xa.z) / (xb.z - xa.z)) * (rb - ra);
            const Vec3 ca = mul_t(Rc, to_world(s_, p_, m, c.a) - tc), cb = mul_t(Rc, to_world(s_, p_, m, c.b) - tc);
            c.za = ca.z;
            c.zb = cb.z;
            const Intrinsics& k = s_.intr;
            c.ua[0] = k.fx * ca.x / ca.z + k.cx; c.ua[1] = k.fy * ca.y / ca.z + k.cy;
            c.ub[0] = k.fx * cb.x / cb.z + k.cx; c.ub[1] = k.fy * cb.y / cb.z + k.cy;
            if (!clip_to_rect(c.ua, c.ub, lo, hx, hy, c.s0, c.s1)) return;
            c.weight = (c.s1 - c.s0) * std::hypot(c.ub[0] - c.ua[0], c.ub[1] - c.ua[1]);
            if (c.weight > 0 && std::isfinite(c.weight)) cands.push_back(c);
        });
    }
    double length = 0;
    for (const Candidate& c : cands) length += c.weight;
    primary_->strata = Strata(cands, s_.edge_spp * length);
    primary_->cands = std::move(cands);
    const int64_t n = primary_->strata.count;
    primary_->weight = n > 0 ? primary_->strata.total / static_cast<double>(n) : 0.0;
    primary_->key = mix64(s_.seed ^ kPrimaryStream);
}

bool BoundaryTerms::make_primary(int64_t k, PrimaryEdgeSample& out) const {
    const TopLevel& top = top_;
    const Mat3 Rc = p_.camera_R();
    const Vec3 tc = p_.camera_t();
    double local;
    const Candidate& c = primary_->cands[primary_->strata.locate(k, primary_->key, local)];
    const MeshBVH& mesh = top.mesh(c.mesh);
    const MeshEdges& E = mesh.edges();
    const double sp = c.s0 + local * (c.s1 - c.s0);
    out.u = c.ua[0] + sp * (c.ub[0] - c.ua[0]);
    out.v = c.ua[1] + sp * (c.ub[1] - c.ua[1]);
    const double lam = (sp / c.zb) / ((1 - sp) / c.za + sp / c.zb);  // perspective-correct point on the edge
    const Vec3 x = c.a + lam * (c.b - c.a);
    const Vec3 xw = to_world(s_, p_, c.mesh, x), xc = mul_t(Rc, xw - tc);
    const Projection pr = project(s_.intr, xc, Vec3{}, s_.grazing_cos);
    if (!pr.valid) return false;
    // outward normal: away from the image direction toward the inside face's third vertex
    const Vec3 x3c = mul_t(Rc, to_world(s_, p_, c.mesh, third_vertex(mesh, c.inside_face, E.vertex[2 * c.edge],
                                                                       E.vertex[2 * c.edge + 1])) - tc) - xc;
    const double mi[2] = {pr.du[0] * x3c.x + pr.du[2] * x3c.z, pr.dv[1] * x3c.y + pr.dv[2] * x3c.z};
    const double tx = c.ub[0] - c.ua[0], ty = c.ub[1] - c.ua[1], tl = std::hypot(tx, ty);
    const double side = (ty * mi[0] - tx * mi[1]) / tl;
    if (!(std::fabs(side) > 0)) return false;
    const double sgn = side > 0 ? -1.0 : 1.0;
    out.nu[0] = sgn * ty / tl;
    out.nu[1] = -sgn * tx / tl;
    if (occluded(top, tc, xw - tc, 1.0 - kDepthTol)) return false;  // the edge point is hidden
    const Vec3 dir = mul(Rc, camera_ray_dir(s_.intr, out.u + kOutsidePx * out.nu[0], out.v + kOutsidePx * out.nu[1]));
    const SingleHit h = hit_beyond_edge(top, tc, dir, xc.z * (1 + kDepthTol), c.mesh, E.face[2 * c.edge],
                                        E.face[2 * c.edge + 1]);
    if (!h.hit) return false;  // background behind: L_B - b = 0
    Vec3 xwB, nwB;
    if (!make_hit_record(top, s_, p_, h.mesh, h.face, h.b1, h.b2, dir, out.back, xwB, nwB)) return false;
    out.back.visible = light_visibility(top, s_, p_, xwB, nwB);
    const SampleEval eB = evaluate_sample(out.back, s_, p_, true);
    if (!eB.valid) return false;
    bool contributes = false;
    for (int ch = 0; ch < 3; ++ch) contributes |= eB.L[ch] != s_.background[ch];
    if (!contributes) return false;
    out.front.x_rest = x;
    out.front.n_rest = Vec3{};
    out.front.mesh = c.mesh;
    out.weight = primary_->weight;
    return true;
}

void BoundaryTerms::plan_shadows() {
    const TopLevel& top = top_;
    const Vec3 tc = p_.camera_t();
    std::vector<Candidate> cands;
    double budget = 0;  // rough image length of the shadow edges: the occluder's edges seen from the camera
    for (int l = 0; l < p_.num_lights; ++l) {
        const Vec3 pl = p_.light_p(l);
        for (int m = 0; m < top.num_meshes(); ++m) {
            if (!Settings::selected(s_.shadow_meshes, m)) continue;
            const MeshBVH& mesh = top.mesh(m);
            const MeshEdges& E = mesh.edges();
            const Vec3 eye = to_rest(s_, p_, m, pl);
            for_each_contour_edge(mesh, eye, [&](int64_t e, uint32_t inside) {
                Candidate c;
                c.mesh = m;
                c.light = l;
                c.edge = e;
                c.inside_face = inside;
                c.a = mesh.vertex(E.vertex[2 * e]);
                c.b = mesh.vertex(E.vertex[2 * e + 1]);
                const Vec3 mid = 0.5 * (c.a + c.b), to_mid = mid - eye, ab = c.b - c.a;
                const double dist = length(to_mid);
                if (!(dist > 0)) return;
                const Vec3 perp = ab - (dot(ab, to_mid) / (dist * dist)) * to_mid;
                const double lp = length(perp);
                c.weight = lp / dist;
                if (!(c.weight > 0) || !std::isfinite(c.weight)) return;
                const double cam_dist = std::max(length(to_world(s_, p_, m, mid) - tc), s_.ray_eps);
                budget += lp * s_.intr.fx / cam_dist;
                cands.push_back(c);
            });
        }
    }
    shadow_->strata = Strata(cands, kShadowOversampling * s_.edge_spp * budget);
    shadow_->cands = std::move(cands);
    shadow_->key = mix64(s_.seed ^ kShadowStream);
}

bool BoundaryTerms::make_shadow(int64_t k, ShadowEdgeSample& out) const {
    const TopLevel& top = top_;
    const Vec3 tc = p_.camera_t();
    const Strata& strata = shadow_->strata;
    const int64_t n = strata.count;
    double lam;
    const Candidate& c = shadow_->cands[strata.locate(k, shadow_->key, lam)];
    const MeshBVH& mesh = top.mesh(c.mesh);
    const MeshEdges& E = mesh.edges();
    const Vec3 pl = p_.light_p(c.light);
    out.light = c.light;
    out.occluder = c.mesh;
    out.e_rest = c.a + lam * (c.b - c.a);
    out.edge_rest = c.b - c.a;
    out.inward_rest = third_vertex(mesh, c.inside_face, E.vertex[2 * c.edge], E.vertex[2 * c.edge + 1]) - out.e_rest;
    out.weight = strata.total / (static_cast<double>(n) * c.weight);
    const Vec3 ew = to_world(s_, p_, c.mesh, out.e_rest);
    if (occluded(top, pl, ew - pl, 1.0 - kDepthTol)) return false;  // the edge is itself in shadow
    const Vec3 to_e = ew - pl;
    const double dist = length(to_e);
    const Vec3 dh = (1.0 / dist) * to_e, inw = mul(p_.mesh_R(c.mesh), out.inward_rest);
    const Vec3 mperp = inw - dot(inw, dh) * dh;
    const double ml = length(mperp);
    if (!(ml > 0)) return false;
    const Vec3 dir = to_e - (kOutsideAngle * dist / ml) * mperp;  // just outside the occluder, seen from the light
    const SingleHit h = hit_beyond_edge(top, pl, dir, 1 + kDepthTol, c.mesh, E.face[2 * c.edge], E.face[2 * c.edge + 1]);
    if (!h.hit) return false;
    const Vec3 y_approx = pl + h.t * dir;
    Vec3 xw, nw;
    if (!make_hit_record(top, s_, p_, h.mesh, h.face, h.b1, h.b2, y_approx - tc, out.receiver, xw, nw))
        return false;
    if (!(point_light_term(xw, nw, pl, s_.light_rmin).g > 0)) return false;  // light and camera on opposite sides
    const ShadowGeometry g = shadow_geometry(out, s_, p_);
    if (!g.ok) return false;
    const Projection& pr = g.rec.proj;
    const double r = s_.filter.radius;  // beyond the filter's reach of the image: no pixel sees it
    if (!(pr.u > 0.5 - r && pr.u < s_.intr.width - 0.5 + r && pr.v > 0.5 - r && pr.v < s_.intr.height - 0.5 + r))
        return false;
    return !occluded(top, tc, xw - tc, 1.0 - kDepthTol);  // the receiver point must be visible from the camera
}

template <class Consume>
void BoundaryTerms::for_each_primary(Consume&& consume) const {
    stream_samples<PrimaryEdgeSample>(
        primary_->strata.count, s_.threads, poll_, [&](int64_t k, PrimaryEdgeSample& out) { return make_primary(k, out); },
        consume);
}

template <class Consume>
void BoundaryTerms::for_each_shadow(Consume&& consume) const {
    stream_samples<ShadowEdgeSample>(
        shadow_->strata.count, s_.threads, poll_, [&](int64_t k, ShadowEdgeSample& out) { return make_shadow(k, out); },
        consume);
}

EdgeCounts BoundaryTerms::counts() const {
    EdgeCounts c;
    c.primary_edges = static_cast<int64_t>(primary_->cands.size());
    c.primary_samples = primary_->strata.count;
    c.shadow_edges = static_cast<int64_t>(shadow_->cands.size());
    c.shadow_samples = shadow_->strata.count;
    for_each_primary([&](const PrimaryEdgeSample&) { ++c.primary_kept; });
    for_each_shadow([&](const ShadowEdgeSample&) { ++c.shadow_kept; });
    return c;
}

void BoundaryTerms::add_gradient(const double* grad_image, ParamSet& out) const {
    // Accumulated serially in sample order: deterministic, and cheap next to the tracing.
    for_each_primary([&](const PrimaryEdgeSample& q) {
        const SampleEval eF = evaluate_sample(q.front, s_, p_, true), eB = evaluate_sample(q.back, s_, p_, true);
        if (!eF.valid || !eB.valid) return;
        double G[3];
        gather(s_, Footprint(s_.filter, q.u, q.v), grad_image, G);
        double f = 0;
        for (int c = 0; c < 3; ++c) f -= q.weight * G[c] * (eB.L[c] - s_.background[c]);
        if (f == 0) return;
        const double fu = f * q.nu[0], fv = f * q.nu[1];
        const Projection &pf = eF.proj, &pb = eB.proj;
        const Vec3 dF{fu * pf.du[0], fv * pf.dv[1], fu * pf.du[2] + fv * pf.dv[2]};
        const Vec3 dB{-fu * pb.du[0], -fv * pb.dv[1], -(fu * pb.du[2] + fv * pb.dv[2])};
        add_point_gradient(p_, q.front.mesh, eF.y, eF.xw, Vec3{}, dF, out);
        add_point_gradient(p_, q.back.mesh, eB.y, eB.xw, Vec3{}, dB, out);
    });
    for_each_shadow([&](const ShadowEdgeSample& q) {
        const ShadowGeometry g = shadow_geometry(q, s_, p_);
        if (!g.ok) return;
        double G[3];
        gather(s_, Footprint(s_.filter, g.rec.proj), grad_image, G);
        const double k = q.weight * g.sign * (G[0] * g.dL[0] + G[1] * g.dL[1] + G[2] * g.dL[2]);
        if (k == 0) return;
        // contribution k * cross(D pi delta, t_img) = Q . delta, delta = P_d w
        const Vec3 Q = (k * g.t_img[1]) * g.du_w + (-k * g.t_img[0]) * g.dv_w;
        const Vec3 r = Q - (dot(g.d, Q) / g.nd) * g.n;  // P_d^T Q
        for (int i = 0; i < 3; ++i) out.light_pos[3 * q.light + i] += (1 - g.s) * r[i];
        add_point_gradient(p_, q.occluder, q.e_rest - pivot_of(s_, q.occluder), g.e_w, g.s * r, Vec3{}, out);
        add_point_gradient(p_, q.receiver.mesh, g.rec.y, g.rec.xw, -r, Vec3{}, out);
    });
}

void BoundaryTerms::add_tangent(const ParamSet& d, double* image) const {
    const ImageView view{image, s_.intr.width, 0, s_.intr.height};
    for_each_primary([&](const PrimaryEdgeSample& q) {
        const SampleEval eF = evaluate_sample(q.front, s_, p_, true), eB = evaluate_sample(q.back, s_, p_, true);
        if (!eF.valid || !eB.valid) return;
        const Vec3 vF = point_motion(p_, d, q.front.mesh, eF.y, Vec3{}, eF.xw, Vec3{}).dxc;
        const Vec3 vB = point_motion(p_, d, q.back.mesh, eB.y, Vec3{}, eB.xw, Vec3{}).dxc;
        const Projection &pf = eF.proj, &pb = eB.proj;
        const double du = (pf.du[0] * vF.x + pf.du[2] * vF.z) - (pb.du[0] * vB.x + pb.du[2] * vB.z);
        const double dv = (pf.dv[1] * vF.y + pf.dv[2] * vF.z) - (pb.dv[1] * vB.y + pb.dv[2] * vB.z);
        const double vn = q.nu[0] * du + q.nu[1] * dv;
        double value[3];
        for (int c = 0; c < 3; ++c) value[c] = -q.weight * (eB.L[c] - s_.background[c]) * vn;
        splat_rgb(Footprint(s_.filter, q.u, q.v), value, view);
    });
    for_each_shadow([&](const ShadowEdgeSample& q) {
        const ShadowGeometry g = shadow_geometry(q, s_, p_);
        if (!g.ok) return;
        const Vec3 de = world_velocity(d, q.occluder, q.e_rest - pivot_of(s_, q.occluder));
        const Vec3 dy = world_velocity(d, q.receiver.mesh, g.rec.y);
        const Vec3 delta = g.project_on_receiver((1 - g.s) * d.light_p(q.light) + g.s * de - dy);
        const double a0 = dot(g.du_w, delta), a1 = dot(g.dv_w, delta);
        const double val = q.weight * g.sign * (a0 * g.t_img[1] - a1 * g.t_img[0]);
        double value[3];
        for (int c = 0; c < 3; ++c) value[c] = g.dL[c] * val;
        splat_rgb(Footprint(s_.filter, g.rec.proj), value, view);
    });
}

}  // namespace tigd
