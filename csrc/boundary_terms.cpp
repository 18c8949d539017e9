#include "boundary_terms.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <numeric>

#include "hit_record.h"
#include "intersections.h"
#include "point_motion.h"
#include "sample_eval.h"
#include "sampler.h"

namespace tigd {

namespace {
// The rays that pass just outside an edge (to find B behind a silhouette, or the
// receiver beyond an occluder's edge) pass kOutsideFloat times the magnitude of
// the coordinates outside it: about one float32 rounding, which the edge's own
// faces (skipped) absorb if the ray lands inside. Any wider offset is a bias:
// beside a cusp of a contour the mesh's own far surface shows in a sliver that
// narrows to nothing at the cusp's vertex, and a wider ray jumps over it onto what
// lies beyond (the bunny before a wall, moved up, read 1.7x its finite differences
// with 10 shadow offsets).
constexpr double kOutsideFloat = 1e-7;
// Where the surface so found behind a silhouette touches the edge point (within
// kOutsideShadowOffsets shadow-ray offsets), B is looked up that far out instead:
// its shadow ray must not start inside F. kOutsidePx is the least image offset then,
// kOutsideMaxPx the most: shadow offsets grow with the coordinates (kFloatOffset), and
// a 1-unit scene 2000 units from the origin had B looked up 30 px out, no longer the
// value beside the edge (its camera-edge term read a third of its finite differences).
constexpr double kOutsidePx = 1e-3;
constexpr double kOutsideMaxPx = 0.05;
constexpr double kOutsideShadowOffsets = 10.0;
// The shadow edges are found and traced with each light moved by kLightNudge (of a
// directional light's direction, of a point light's farthest distance from the occluder)
// along a fixed direction, off every axis and diagonal. Where a light lies in a face's plane (a
// sun straight down on a box's sides) the face is edge-on: whether its edges are light
// contours and whether a ray toward the light that runs along it is blocked where it
// leaves it are both decided by rounding, one edge and one ray at a time, and need not
// agree (an icosphere's shadow read 8 % low). Nudged, every such face is lit or not, the
// same for every decision, and the rays toward the light leave it at an angle float32
// resolves. The shadow edges move by kLightNudge of their distances from the occluder,
// far below a pixel; the image, the shading and their derivatives use the light itself.
constexpr double kLightNudge = 1e-5;
// Depth gaps below kFloatGap * (magnitude of the coordinates) + kFeatureGap * (the
// edge's length) do not separate two surfaces: float32 tracing cannot resolve
// the first, and the second is far below any feature of the edge sampled.
// Both are absolute lengths: neither grows with the distance to the camera or light.
constexpr double kFloatGap = 2e-6;
constexpr double kFeatureGap = 1e-4;
// The points where the two surfaces of an intersection curve are shaded lie this
// many shadow-ray offsets off the curve (divided by the sine of their angle): as close as
// keeps their shadow rays outside the other mesh (kBandMargin), since the side values can
// change fast beside the curve (where a shadow boundary meets it at a shallow angle, the
// gradient moved linearly with this distance: 20 offsets read 17 % low, 2 read 6 %).
constexpr double kSideOffsets = 2.0;
// A smooth receiver's rendered shadow edge point is solved by kLiftSteps fixed-point steps (each
// moves the terminator point with p). A fixed count, not a tolerance: the point stays a smooth
// function of the poses (where rounding decided the count, a fit split over two processes left
// the single-process one by 1e-6). Three steps left it up to 3 % of a face off on an 80-face
// sphere, so that points near a face edge were solved across it from both faces and dropped as
// on neither (1.5 % of the samples; the shadow gradient read 2.6 % low); six settle it there.
// A step that moves p more than twice as far as the one before ends them at the point before it:
// where the light grazes the face each step moved p further off it (to 1e13 after seven steps on
// the bunny), while where the start point's clamp to the face switches it alternates, unharmed.
constexpr int kLiftSteps = 6;
constexpr double kMaxCoordinate = 1e15;  // the Python boundary's bound on coordinates (_checks.py)
constexpr double kBandMargin = 0.25;  // see make_intersection: how far outside the dark band, in eps / sin
constexpr int64_t kMaxSamples = int64_t{1} << 24;
// Shadow samples per unit of budget (the occluder edges' projected length times
// edge_spp): a third or less of them reach a receiver visible from the camera,
// and the shadow term is often the larger one (tests/test_boundary_terms.py).
constexpr double kShadowOversampling = 4.0;
// Shadow samples go mostly where they can count: each light contour edge is
// tried once at its midpoint (does the shadow boundary there fall on a receiver
// the camera sees?), and an edge whose midpoint does not gets this fraction of
// its share. Every edge keeps a positive density (samples are weighted by it),
// so the estimate stays unbiased; only its noise moves between edges.
constexpr double kShadowPilotFloor = 0.25;
// An edge whose midpoint fails is tried again near both ends where that can save more
// rays than the tries cost (its samples at its share less those at Settings::edge_end_floor
// exceed the tries); if those fail too it gets the end floor. Camera contour edges are tried
// likewise, at the midpoint first. On the benchmark meshes the edges that fail all three
// held most of either term's samples and almost none of those that count (README, Numbers:
// round 13).
constexpr double kEndInset = 1e-3;  // where along the edge (from each end) the end tries are made
// Likewise a silhouette edge near which no camera sample hit a surface deeper
// than the edge (times 1 + kGuideMargin: the edge's own surface recedes beside it)
// gets Settings::primary_guide_floor of its share of the primary samples (depth_guide.h).
constexpr double kGuideMargin = 0.02;
constexpr int64_t kBatch = int64_t{1} << 16;  // samples traced, used and dropped at a time: memory stays bounded
// Samples claimed by a thread at a time: small, so that a few hundred (the pilots, or a small
// image's samples) still spread evenly over the threads; results come back in sample order.
constexpr int kChunk = 32;
constexpr uint64_t kPrimaryStream = 0x9C6E8F1D2A3B4C5Dull, kShadowStream = 0x1F2E3D4C5B6A7988ull,
                   kIntersectionStream = 0x5A17C3E9B2D4F601ull;

// An edge (or intersection segment) as a sampling candidate; `weight` is its share of the samples.
struct Candidate {
    int mesh = 0, light = -1;
    int64_t edge = 0;          // edge of `mesh`, or the intersection segment
    int inside = 0;            // which of the edge's faces tells the covered side (MeshEdges::opposite)
    Vec3 a, b;                 // rest frame of `mesh` (intersections: world); primary: clipped to z >= znear
    double za = 1, zb = 1;     // camera depths of a and b
    double ua[2] = {0, 0}, ub[2] = {0, 0};
    double s0 = 0, s1 = 1;     // image-linear parameter range within the filter's reach
    double weight = 0;         // primary and intersections: image length; shadow: angle subtended at the light
    double share = 1;          // primary: the factor its guide and tries put on its weight
    // mesh edges only, copied from MeshEdges when the edge is kept (each sample would otherwise
    // miss the cache on three scattered arrays): the opposite vertex of face `inside` (rest
    // frame), the edge's faces and its full length
    Vec3 opposite;
    int64_t faces[2] = {-1, -1};
    double feature = 0;
    void take_neighbours(const MeshEdges& E) {
        opposite = E.opposite_point(edge, inside);
        faces[0] = E.face[2 * edge];
        faces[1] = E.face[2 * edge + 1];
        feature = length(E.end(edge, 1) - E.end(edge, 0));
    }
    SkipFaces own_faces() const {  // the faces a ray through the edge ignores
        SkipFaces f;
        f.mesh[0] = f.mesh[1] = mesh;
        f.face[0] = faces[0];
        f.face[1] = faces[1];
        return f;
    }
};

Vec3 pivot_of(const Settings& s, int m) { return ParamSet::load_vec(&s.pivots[3 * m]); }
Vec3 to_world(const Settings& s, const ParamSet& p, int m, const Vec3& x) {
    return mul(p.mesh_R(m), x - pivot_of(s, m)) + pivot_of(s, m) + p.mesh_t(m);
}
Vec3 to_rest(const Settings& s, const ParamSet& p, int m, const Vec3& xw) {
    return mul_t(p.mesh_R(m), xw - pivot_of(s, m) - p.mesh_t(m)) + pivot_of(s, m);
}
double max_abs(const Vec3& v) { return std::max({std::fabs(v.x), std::fabs(v.y), std::fabs(v.z)}); }

// See kFloatGap: the depth gap that separates two surfaces on the ray from `from` to `to`.
double depth_gap(const Vec3& from, const Vec3& to, double feature) {
    return kFloatGap * (max_abs(from) + max_abs(to) + length(to - from)) + kFeatureGap * feature;
}

// See kLightNudge: the light that mesh m's shadow edges are found with. Two fixed unit
// directions; a directional light is turned toward the one further from its own direction,
// a point light moved by kLightNudge of its farthest distance from m's bounding sphere
// (not the scene's: beside a large floor that would turn a small occluder's rays by far more).
Vec3 nudged_light(LightKind kind, const Vec3& lv, const Settings& s, const ParamSet& p, int m, const MeshEdges& E) {
    static const Vec3 ua = (1.0 / std::sqrt(3.0 + 0.9)) * Vec3{1.0, 1.1, 1.3};
    static const Vec3 ub = (1.0 / std::sqrt(1.69 + 0.16 + 2.25)) * Vec3{-1.3, 0.4, 1.5};
    if (kind == LightKind::Directional) {
        const double len = length(lv);
        if (!(len > 0)) return lv;
        const Vec3 d = (1.0 / len) * lv;
        const Vec3 u = std::fabs(dot(ua, d)) <= std::fabs(dot(ub, d)) ? ua : ub;
        const Vec3 side = u - dot(u, d) * d;
        return lv + (kLightNudge * len / length(side)) * side;
    }
    const double reach = length(to_world(s, p, m, E.centre) - lv) + 0.5 * E.size;
    return lv + (kLightNudge * reach) * ua;
}

// Whether faces f and g of `mesh` share a vertex, by welded position: the copies of a vertex
// along a UV or normal seam are one (by input ids the faces across a seam shared none, and a
// shadow sample whose rendered edge crossed one stayed off it: 1.5 % low on a seamed sphere).
bool share_a_vertex(const MeshBVH& mesh, uint32_t f, uint32_t g) {
    const std::vector<uint32_t>& weld = mesh.edges().weld;
    const uint32_t *a = mesh.face(f), *b = mesh.face(g);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            if (weld[a[i]] == weld[b[j]]) return true;
    return false;
}

// The image's shadow edge lies where the rendered shadow rays graze the occluder: a receiver
// point p's ray leaves from its start point (p, or on a smooth mesh its terminator point) plus
// eps n (hit_record.h: shadow_ray; n the geometric normal, toward the camera), so p sits where
// that origin lies on the sample's ray from the light, not where the ray meets the face. Moves
// the receiver record at xw (Embree's float hit) there, solved from the ray's meeting with the
// face's plane in double (a float hit on a large face is coarse); on a smooth mesh the start
// point's offset from p varies over the face, so the solve takes kLiftSteps fixed-point steps,
// a flat mesh one. A sample left
// on the geometric edge sat off the rendered one: beside a 1000-unit ground quad (eps ~ 1e-6 of
// its size) a small occluder's shadow gradient read half its finite differences, and on a
// smooth low-poly sphere 10 % off. Where p would leave the face it is solved again on the face
// beside it that the ray finds; if it lies on neither, false: the image has no moving shadow edge
// there. Where no such face is found (a light grazing it) the record stays where it was.
bool on_rendered_shadow_edge(const TopLevel& top, const Settings& s, const ParamSet& p, const MeshLook& look,
                             const Vec3& origin, const Vec3& to_light, HitRecord& rec, Vec3& xw, Vec3& nw) {
    const double len = length(to_light);
    const Vec3 u = (1.0 / len) * to_light;
    if (!(len > 0)) return true;
    const int m = rec.mesh;
    const MeshBVH& mesh = top.mesh(m);
    const Mat3 R = p.mesh_R(m);
    const Vec3 pivot = pivot_of(s, m), t = p.mesh_t(m);
    Vec3 lift;  // the last step's offset from p to its ray's origin
    // on the face of `at` (normal n): the point whose ray origin lies on the sample's ray; whether it lies in the face
    auto solve = [&](HitRecord& at, const Vec3& n, Vec3& x) {
        const double nu = dot(n, u);
        if (!(nu > 0)) return false;
        const Vec3 v0 = to_world(s, p, m, mesh.vertex(mesh.face(at.face)[0]));
        auto place = [&](const Vec3& y) {  // `at` at world point y of its face's plane: whether y lies in the face
            at.x_rest = to_rest(s, p, m, y);
            double b1, b2;
            barycentrics(mesh, at.face, at.x_rest, b1, b2);
            at.b1 = static_cast<float>(b1);
            at.b2 = static_cast<float>(b2);
            return b1 >= 0 && b2 >= 0 && b1 + b2 <= 1;
        };
        x = origin + (dot(n, v0 - origin) / nu) * u;  // where the ray meets the face's plane
        double last_move = INFINITY;
        for (int step = 0; step < (look.smooth() ? kLiftSteps : 1); ++step) {
            Vec3 ns_w, start = x;  // a flat mesh's rays start at the point itself
            if (look.smooth()) {
                place(x);
                shading_frame(mesh, look, at, R, pivot, t, x, n, ns_w, start);
            }
            lift = shadow_ray_origin(s, m, x, n, start) - x;
            const Vec3 next = origin + (dot(n, v0 + lift - origin) / nu) * u - lift;
            const double moved = length(next - x);
            if (!(moved <= 2 * last_move)) break;  // moving off: see kLiftSteps
            x = next;
            last_move = moved;
        }
        return place(x);
    };
    HitRecord at = rec;
    Vec3 x;
    if (!solve(at, nw, x)) {
        // the rendered edge lies on another face (by up to a pixel on a coarse smooth mesh, whose
        // terminator points stand off its faces): the sample's ray shifted by the lift meets it there.
        // Traced across a short stretch about x toward the light, from below: the receiver is the
        // nearest surface there (from above, an occluder closer than the stretch was hit); and a
        // face beside the first only (on one mesh the occluder's faces are no receiver)
        const double reach = 4 * length(lift) + s.ray_eps(m);
        if (!(reach < kMaxCoordinate && max_abs(x) < kMaxCoordinate)) return true;  // a light grazing the face
        const SingleHit h = first_hit(top, x - reach * u, u, 0.0, 2 * reach);
        Vec3 xn, nn;
        if (!h.hit || static_cast<int>(h.mesh) != m || h.face == rec.face || !share_a_vertex(mesh, h.face, rec.face) ||
            !make_hit_record(top, s, p, h.mesh, h.face, h.b1, h.b2, -1.0 * nw, at, xn, nn))
            return true;  // not found: left where Embree put it
        // on neither face: a flat mesh's faces lift their rays along different normals, so the
        // image's shadow edge steps along the face edge between them, which does not move
        if (!solve(at, nn, x)) return false;
        nw = nn;
    }
    rec = at;
    xw = x;
    return true;
}

// Whether something other than `skip` lies between `from` and `to`, nearer than the gap.
bool hidden(const TopLevel& top, const Vec3& from, const Vec3& to, double gap, const SkipFaces& skip) {
    const double dist = length(to - from);
    if (!(dist > gap)) return false;
    return first_hit_except(top, from, to - from, 0.0, 1.0 - gap / dist, skip).hit;
}

// The first hit past an edge point on o + t dir (not one of `skip`), traced as one ray from o: false
// when something lies before t_hidden (the edge point itself is hidden from o). Hits before t_beyond
// are the edge's own surface and are passed (the ray is traced on from t_beyond).
bool first_hit_past_edge(const TopLevel& top, const Vec3& o, const Vec3& dir, double t_hidden, double t_beyond,
                         const SkipFaces& skip, SingleHit& h) {
    h = first_hit_except(top, o, dir, 0.0, INFINITY, skip);
    if (h.hit && h.t < t_hidden) return false;
    if (h.hit && h.t < t_beyond) h = first_hit_except(top, o, dir, t_beyond, INFINITY, skip);
    return true;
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

// Frames a candidate for sampling in the image: clips the segment (end points
// a, b in the candidate's own frame, wa, wb in the world) to z >= znear and to
// the band the filter reaches, and sets its image end points and weight.
// False when nothing of it is left.
bool frame_in_image(const SampleContext& ctx, const Vec3& wa, const Vec3& wb, double znear, Candidate& c) {
    const Vec3 xa = mul_t(ctx.Rc, wa - ctx.tc), xb = mul_t(ctx.Rc, wb - ctx.tc);
    if (xa.z < znear && xb.z < znear) return false;
    const Vec3 ra = c.a, rb = c.b;  // clip the part behind the camera (every frame is affine to the world)
    double t0 = 0, t1 = 1;
    if (xa.z < znear) t0 = (znear - xa.z) / (xb.z - xa.z);
    if (xb.z < znear) t1 = (znear - xa.z) / (xb.z - xa.z);
    c.a = ra + t0 * (rb - ra);
    c.b = ra + t1 * (rb - ra);
    const Vec3 ca = xa + t0 * (xb - xa), cb = xa + t1 * (xb - xa);
    c.za = ca.z;
    c.zb = cb.z;
    const Intrinsics& k = ctx.intr;
    c.ua[0] = k.fx * ca.x / ca.z + k.cx; c.ua[1] = k.fy * ca.y / ca.z + k.cy;
    c.ub[0] = k.fx * cb.x / cb.z + k.cx; c.ub[1] = k.fy * cb.y / cb.z + k.cy;
    const double r = ctx.s.filter.radius, lo = 0.5 - r, hx = k.width - 0.5 + r, hy = k.height - 0.5 + r;
    if (!clip_to_rect(c.ua, c.ub, lo, hx, hy, c.s0, c.s1)) return false;
    c.weight = (c.s1 - c.s0) * std::hypot(c.ub[0] - c.ua[0], c.ub[1] - c.ua[1]);
    return c.weight > 0 && std::isfinite(c.weight);
}

// Image point of a framed candidate at `local` in [0, 1) of its clipped range,
// and the perspective-correct parameter of that point on the segment a-b.
double image_point(const Candidate& c, double local, double& u, double& v) {
    const double sp = c.s0 + local * (c.s1 - c.s0);
    u = c.ua[0] + sp * (c.ub[0] - c.ua[0]);
    v = c.ua[1] + sp * (c.ub[1] - c.ua[1]);
    return (sp / c.zb) / ((1 - sp) / c.za + sp / c.zb);
}

// Coincident edges of different meshes (the same card loaded twice) are one
// boundary: keep the first of each group. `w` holds the world end points.
void drop_coincident(std::vector<Candidate>& cands, const std::vector<std::array<Vec3, 2>>& w) {
    const size_t n = cands.size();
    // only edges of two different meshes can coincide (each mesh's own are merged by welding)
    bool several = false;
    for (size_t i = 1; i < n && !several; ++i) several = cands[i].mesh != cands[0].mesh;
    if (!several) return;
    std::vector<size_t> order(n);
    std::iota(order.begin(), order.end(), 0);
    auto key = [&](size_t i) { return std::min(w[i][0].x, w[i][1].x); };
    std::sort(order.begin(), order.end(), [&](size_t a, size_t b) { return key(a) != key(b) ? key(a) < key(b) : a < b; });
    std::vector<char> drop(n, 0);
    for (size_t oi = 0; oi < n; ++oi) {
        const size_t i = order[oi];
        const double tol = 1e-6 * length(w[i][1] - w[i][0]) + 1e-12 * (max_abs(w[i][0]) + max_abs(w[i][1]));
        for (size_t oj = oi + 1; oj < n && key(order[oj]) - key(i) <= tol; ++oj) {
            const size_t j = order[oj];
            if (cands[i].mesh == cands[j].mesh || cands[i].light != cands[j].light) continue;
            const bool same = (length(w[i][0] - w[j][0]) <= tol && length(w[i][1] - w[j][1]) <= tol) ||
                              (length(w[i][0] - w[j][1]) <= tol && length(w[i][1] - w[j][0]) <= tol);
            if (same) drop[std::max(i, j)] = 1;
        }
    }
    size_t out = 0;
    for (size_t i = 0; i < n; ++i)
        if (!drop[i]) cands[out++] = cands[i];
    cands.resize(out);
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
    std::vector<IntersectionSegment> segments;  // intersection term: what cands[i].edge refers to
    Strata strata;
    double weight = 0;  // primary and intersections: image arc length per sample (primary: per unit of share)
    double samples = 0;  // shadows: how many samples, before guide_shadows stratifies
    uint64_t key = 0;
    void stratify(std::vector<Candidate>&& c, double samples, uint64_t stream_key) {
        strata = Strata(c, samples);
        cands = std::move(c);
        weight = strata.count > 0 ? strata.total / static_cast<double>(strata.count) : 0.0;
        key = stream_key;
    }
};

namespace {
// Runs f(chunk, k) for every k in [k0, k1), in parallel chunks of kChunk consecutive k.
int chunks_of(int64_t k0, int64_t k1) { return static_cast<int>((k1 - k0 + kChunk - 1) / kChunk); }
template <class F>
void parallel_chunks(int64_t k0, int64_t k1, int threads, const Poll& poll, F&& f) {
    parallel_for(
        chunks_of(k0, k1), threads,
        [&](int c) {
            const int64_t end = std::min<int64_t>(k1, k0 + static_cast<int64_t>(c + 1) * kChunk);
            for (int64_t k = k0 + static_cast<int64_t>(c) * kChunk; k < end; ++k) f(c, k);
        },
        poll);
}

// try_at(i) for every i in [0, n) in parallel (the pilots and tries of the sampling plans): whether each succeeded.
template <class Try>
std::vector<char> tried_in_parallel(int64_t n, int threads, const Poll& poll, Try&& try_at) {
    std::vector<char> out(static_cast<size_t>(n), 0);
    if (n > 0) parallel_chunks(0, n, threads, poll, [&](int, int64_t i) { out[static_cast<size_t>(i)] = try_at(i); });
    return out;
}

// Runs make(k, out) for samples [k0, k1) in parallel; the results come back in sample order.
template <class T, class Make>
std::vector<T> sample_in_parallel(int64_t k0, int64_t k1, int threads, const Poll& poll, Make&& make) {
    std::vector<std::vector<T>> parts(chunks_of(k0, k1));
    parallel_chunks(k0, k1, threads, poll, [&](int c, int64_t k) {
        T out;
        if (make(k, out)) parts[c].push_back(out);
    });
    std::vector<T> all;
    for (auto& part : parts) all.insert(all.end(), part.begin(), part.end());
    return all;
}

// Samples [0, n) traced in batches of kBatch (in parallel), each batch handed
// to consume in sample order and dropped; Ctrl-C is honoured between batches.
template <class T, class Make, class Consume>
void stream_samples(int64_t n, int threads, const Poll& poll, Make&& make, Consume&& consume) {
    for (int64_t k0 = 0; k0 < n; k0 += kBatch) {
        for (const T& q : sample_in_parallel<T>(k0, std::min(n, k0 + kBatch), threads, poll, make)) consume(q);
        poll.check();
    }
}

// A hit record for a point x (world) on face f of mesh m, its normal facing `eye`, with its light visibility.
bool surface_record(const TopLevel& top, const SampleContext& c, int m, uint32_t f, const Vec3& x, const Vec3& eye,
                    HitRecord& rec) {
    const Settings& s = c.s;
    Vec3 xr, n;
    top.mesh(m).surface(f, 1.0 / 3, 1.0 / 3, xr, n);
    const double len = length(n);
    if (!(len > 0)) return false;
    n = (1.0 / len) * n;
    Vec3 nw = mul(c.p.mesh_R(m), n);
    if (dot(nw, eye - x) < 0) { n = -n; nw = -nw; }
    rec.x_rest = to_rest(s, c.p, m, x);
    rec.n_rest = n;
    rec.mesh = m;
    rec.face = f;
    double b1, b2;
    barycentrics(top.mesh(m), f, rec.x_rest, b1, b2);
    rec.b1 = static_cast<float>(b1);
    rec.b2 = static_cast<float>(b2);
    rec.visible = light_visibility(top, s, c.p, c.look.of(m), rec, x, nw);
    return true;
}

// The geometry of a shadow-edge sample at the current pose (see the header).
// The lit-side point y lies on the ray through the edge point e: from a
// point light y = p + s d with d = e - p; from a directional light
// y = e + s d with d its unit direction. Its velocity relative to the
// receiver is the oblique projection P_d (along d, onto the receiver's
// plane) of  e_coef * de + (the light's own motion) - dy_R. On a smooth
// receiver the image's edge is where the shadow rays' start points (the
// terminator points, off the face) meet the boundary: its map M solves
// J dx = w + alpha d for dx in the face's plane, J their derivative over it.
struct ShadowGeometry {
    bool ok = false;
    SampleEval rec;       // the receiver point
    Vec3 e_w, d, n;       // occluder edge point, ray direction, receiver normal (world)
    double s = 0, nd = 0; // ray parameter of y; nd = n.d
    double e_coef = 1;    // how far y moves per unit motion of e (s for a point light, 1 for a directional one)
    Vec3 du_w, dv_w;      // rows of d(u, v) / d x_world at the receiver
    double t_img[2] = {0, 0};  // image tangent of the shadow edge per unit of the edge parameter
    double sign = 0;      // orients nu_lit (toward the shadow)
    double dL[3] = {0, 0, 0};
    bool mapped = false;  // a smooth receiver: M = t1 ra^T + t2 rb^T in place of P_d
    Vec3 t1, t2, ra, rb;
    Vec3 project_on_receiver(const Vec3& v) const {  // P_d v, or M v
        return mapped ? dot(ra, v) * t1 + dot(rb, v) * t2 : v - (dot(n, v) / nd) * d;
    }
    Vec3 project_on_receiver_t(const Vec3& Q) const {  // its transpose
        return mapped ? dot(t1, Q) * ra + dot(t2, Q) * rb : Q - (dot(d, Q) / nd) * n;
    }
};

// M for a smooth receiver (see ShadowGeometry): with dx = a t1 + b t2 (the face's plane),
// [J t1, J t2, -d] (a, b, alpha) = w, solved by Cramer's rule. False where it is singular.
bool map_on_smooth_receiver(const HitRecord& rec, const MeshBVH& mesh, const MeshLook& look, const Mat3& R,
                            ShadowGeometry& g) {
    const uint32_t* fv = mesh.face(rec.face);
    const Vec3 v[3] = {mesh.vertex(fv[0]), mesh.vertex(fv[1]), mesh.vertex(fv[2])};
    const Vec3 e1 = v[1] - v[0];
    const double l1 = length(e1);
    if (!(l1 > 0)) return false;
    const Vec3 t1 = (1.0 / l1) * e1, t2 = cross(rec.n_rest, t1);
    auto J = [&](const Vec3& dp) {
        return mul(R, terminator_point_derivative(rec.x_rest, v, look.corner_normal, rec.face, rec.b1, rec.b2,
                                                  rec.n_rest, dp));
    };
    const Vec3 a1 = J(t1), a2 = J(t2), a3 = -1.0 * g.d;
    const Vec3 c23 = cross(a2, a3), c31 = cross(a3, a1);
    const double det = dot(a1, c23);
    if (!(std::fabs(det) > 0)) return false;
    g.t1 = mul(R, t1);
    g.t2 = mul(R, t2);
    g.ra = (1.0 / det) * c23;
    g.rb = (1.0 / det) * c31;
    g.mapped = true;
    return true;
}

ShadowGeometry shadow_geometry(const ShadowEdgeSample& q, const SampleContext& c) {
    const Settings& s = c.s;
    const ParamSet& p = c.p;
    ShadowGeometry g;
    g.rec = evaluate_sample(q.receiver, c, true);
    if (!g.rec.valid) return g;
    const LightKind kind = s.light_kind[q.light];
    const Vec3 lv = p.light_v(q.light);
    g.e_w = to_world(s, p, q.occluder, q.e_rest);
    g.n = g.rec.nw;
    const int R = q.receiver.mesh;
    const MeshLook& look = c.look.of(R);
    // the point of the sample's ray the receiver's rendered shadow ray leaves from (on_rendered_shadow_edge):
    // eps off a flat receiver's point (2 % of a 1-unit scene's size 2000 units from the origin), up
    // to a pixel off a smooth one's
    Vec3 start = g.rec.xw;
    if (look.smooth()) {
        Vec3 ns_w;
        shading_frame(*c.meshes[R], look, q.receiver, p.mesh_R(R), pivot_of(s, R), p.mesh_t(R), g.rec.xw, g.n, ns_w,
                      start);
    }
    const Vec3 on_ray = shadow_ray_origin(s, R, g.rec.xw, g.n, start);
    if (kind == LightKind::Point) {
        g.d = g.e_w - lv;
        const double dd = dot(g.d, g.d);
        if (!(dd > 0)) return g;
        g.s = dot(on_ray - lv, g.d) / dd;
        g.e_coef = g.s;
    } else {
        const double len = length(lv);
        if (!(len > 0)) return g;
        g.d = (1.0 / len) * lv;
        g.s = dot(on_ray - g.e_w, g.d);
        g.e_coef = 1.0;
    }
    g.nd = dot(g.n, g.d);
    if (g.nd == 0) return g;
    if (look.smooth() && !map_on_smooth_receiver(q.receiver, *c.meshes[R], look, p.mesh_R(R), g)) return g;
    const Mat3 Ro = p.mesh_R(q.occluder);
    const Projection& pr = g.rec.proj;
    g.du_w = mul(c.Rc, Vec3{pr.du[0], pr.du[1], pr.du[2]});
    g.dv_w = mul(c.Rc, Vec3{pr.dv[0], pr.dv[1], pr.dv[2]});
    const Vec3 t3 = g.e_coef * g.project_on_receiver(mul(Ro, q.edge_rest));
    const Vec3 m3 = g.e_coef * g.project_on_receiver(mul(Ro, q.inward_rest));
    g.t_img[0] = dot(g.du_w, t3);
    g.t_img[1] = dot(g.dv_w, t3);
    const double cr = dot(g.du_w, m3) * g.t_img[1] - dot(g.dv_w, m3) * g.t_img[0];
    if (!(std::fabs(cr) > 0)) return g;
    g.sign = cr > 0 ? 1.0 : -1.0;
    const double lt = light_value(kind, g.rec.xw, g.rec.ns_w, lv, s.light_rmin(R));
    for (int ch = 0; ch < 3; ++ch)
        g.dL[ch] = albedo_of(c, R, ch) * g.rec.base[ch] * p.light_I[3 * q.light + ch] * lt;
    g.ok = lt > 0;
    return g;
}

// How the shadow edge moves with the light: for a point light (1 - s) times
// the light's velocity, for a directional one s times the turn of its unit direction.
Vec3 light_shift(const ShadowGeometry& g, LightKind kind, const Vec3& light_vec, const Vec3& dvec) {
    if (kind == LightKind::Point) return (1 - g.s) * dvec;
    const double len = length(light_vec);
    return (g.s / len) * (dvec - dot(dvec, g.d) * g.d);
}

// The geometry of an intersection sample at the current pose: the curve's
// image velocity along nu is kappa_A (n_A . v_A) + kappa_B (n_B . v_B), with
// v the camera-frame velocities of the two surfaces' points and n their normals.
struct IntersectionGeometry {
    bool ok = false;
    SampleEval e[2];
    Vec3 phi;               // nu^T d pi / d x_cam: image motion along nu per camera-frame motion
    double kappa[2] = {0, 0};
};

IntersectionGeometry intersection_geometry(const IntersectionSample& q, const SampleContext& c) {
    IntersectionGeometry g;
    for (int k = 0; k < 2; ++k) {
        g.e[k] = evaluate_sample(q.side[k], c, true);
        if (!g.e[k].valid) return g;
    }
    const Projection& pr = g.e[0].proj;
    g.phi = Vec3{q.nu[0] * pr.du[0] + q.nu[1] * pr.dv[0], q.nu[0] * pr.du[1] + q.nu[1] * pr.dv[1],
                 q.nu[0] * pr.du[2] + q.nu[1] * pr.dv[2]};
    const Vec3 &na = g.e[0].nc, &nb = g.e[1].nc;
    const double cs = dot(na, nb), det = 1 - cs * cs;
    if (!(det > 1e-12)) return g;  // the surfaces touch tangentially: no curve to speak of
    const double pa = dot(g.phi, na), pb = dot(g.phi, nb);
    g.kappa[0] = (pa - cs * pb) / det;
    g.kappa[1] = (pb - cs * pa) / det;
    g.ok = true;
    return g;
}

// Whether a camera sample near the framed candidate's image segment hit deeper than
// the edge there: steps of at most a pixel, the depth interpolated perspective-correctly.
bool seen_behind(const DepthGuide& guide, const Candidate& c) {
    const double du = c.ub[0] - c.ua[0], dv = c.ub[1] - c.ua[1];
    const double px = (c.s1 - c.s0) * std::hypot(du, dv);
    const int steps = static_cast<int>(std::min(std::ceil(px), 1e6)) + 1;
    for (int i = 0; i <= steps; ++i) {
        const double sp = c.s0 + (c.s1 - c.s0) * i / steps;
        const double z = 1.0 / ((1 - sp) / c.za + sp / c.zb);
        if (guide.deeper_near(c.ua[0] + sp * du, c.ua[1] + sp * dv, z * (1 + kGuideMargin))) return true;
    }
    return false;
}

// Whether a sample's value differs from the background in any channel (else it contributes nothing).
bool differs_from_background(const SampleEval& e, const SampleContext& c) {
    for (int ch = 0; ch < c.s.channels.count; ++ch)
        if (e.value[ch] != c.background(ch)) return true;
    return false;
}
}  // namespace

BoundaryTerms::BoundaryTerms(const TopLevel& top, const SampleContext& context, const Poll& poll,
                             const DepthGuide* guide)
    : top_(top), c_(context), s_(context.s), p_(context.p), poll_(poll), guide_(guide), primary_(new EdgePlan),
      intersection_(new EdgePlan) {
    for (int l = 0; l < p_.num_lights; ++l) shadow_.emplace_back(new EdgePlan);
    if (s_.edge_spp <= 0) return;
    const bool shadows = s_.shadow_edges && s_.channels.rgb == 0;
    // the plans are independent (camera contours, intersection curves, light contours): one thread each
    std::vector<void (BoundaryTerms::*)()> plans;
    if (s_.primary_edges) plans.push_back(&BoundaryTerms::plan_primary);
    if (!s_.intersection_pairs.empty()) plans.push_back(&BoundaryTerms::plan_intersections);
    if (shadows) plans.push_back(&BoundaryTerms::plan_shadows);
    if (plans.size() == 1) {
        (this->*plans[0])();
    } else {
        parallel_for(static_cast<int>(plans.size()), s_.threads, [&](int i) { (this->*plans[i])(); }, poll_);
    }
    // the tries run their own parallel loops, from this (the polling) thread
    if (s_.primary_edges) guide_primary();
    if (shadows) guide_shadows();
}

BoundaryTerms::~BoundaryTerms() = default;

void BoundaryTerms::plan_primary() {
    std::vector<Candidate> cands;
    std::vector<std::array<Vec3, 2>> ends;
    for (int m = 0; m < top_.num_meshes(); ++m) {
        if (!Settings::selected(s_.primary_meshes, m)) continue;
        const MeshEdges& E = top_.mesh(m).edges();
        const Vec3 eye_c = to_rest(s_, p_, m, c_.tc) - E.centre;
        for_each_contour(E, eye_c, true, [&](int64_t e, int inside) {
            Candidate c;
            c.inside = inside;
            c.mesh = m;
            c.edge = e;
            c.a = E.end(e, 0);
            c.b = E.end(e, 1);
            const Vec3 wa = to_world(s_, p_, m, c.a), wb = to_world(s_, p_, m, c.b);
            if (!frame_in_image(c_, wa, wb, s_.ray_eps(m), c)) return;
            c.take_neighbours(E);
            cands.push_back(c);
            ends.push_back({wa, wb});
        });
    }
    drop_coincident(cands, ends);
    for (Candidate& c : cands)
        if (guide_ && !seen_behind(*guide_, c)) {
            c.share = s_.primary_guide_floor;
            c.weight *= s_.primary_guide_floor;
        }
    primary_->cands = std::move(cands);  // stratified by guide_primary
}

void BoundaryTerms::guide_primary() {
    EdgePlan& plan = *primary_;
    // the edges whose samples at their share, less those at the end floor, could pay for three tries
    std::vector<int64_t> tried;
    for (size_t i = 0; i < plan.cands.size(); ++i) {
        const Candidate& c = plan.cands[i];
        if (s_.edge_spp * (c.weight / c.share) * (c.share - s_.edge_end_floor) > 3.0)
            tried.push_back(static_cast<int64_t>(i));
    }
    const std::vector<char> seen =
        tried_in_parallel(static_cast<int64_t>(tried.size()), s_.threads, poll_, [&](int64_t j) {
            PrimaryEdgeSample probe;
            const size_t i = static_cast<size_t>(tried[j]);
            return primary_at(i, 0.5, probe) || primary_at(i, kEndInset, probe) || primary_at(i, 1 - kEndInset, probe);
        });
    std::vector<Candidate> cands = std::move(plan.cands);
    for (size_t j = 0; j < tried.size(); ++j)
        if (!seen[j]) {
            Candidate& c = cands[tried[j]];
            c.weight *= s_.edge_end_floor / c.share;
            c.share = s_.edge_end_floor;
        }
    double guided = 0;
    for (const Candidate& c : cands) guided += c.weight;
    // the same samples per unit of weight as without the guide: edges with something behind keep their share
    plan.stratify(std::move(cands), s_.edge_spp * guided, mix64(s_.seed ^ kPrimaryStream));
}

bool BoundaryTerms::make_primary(int64_t k, PrimaryEdgeSample& out) const {
    double local;
    const size_t i = primary_->strata.locate(k, primary_->key, local);
    return primary_at(i, local, out);
}

bool BoundaryTerms::primary_at(size_t cand, double local, PrimaryEdgeSample& out) const {
    const TopLevel& top = top_;
    const Mat3& Rc = c_.Rc;
    const Vec3& tc = c_.tc;
    const Candidate& c = primary_->cands[cand];
    const double lam = image_point(c, local, out.u, out.v);
    const Vec3 x = c.a + lam * (c.b - c.a);
    const Vec3 xw = to_world(s_, p_, c.mesh, x), xc = mul_t(Rc, xw - tc);
    const Projection pr = project(c_.intr, xc, Vec3{}, s_.grazing_cos);
    if (!pr.valid) return false;
    // outward normal: away from the image direction toward the covered side (the opposite vertex)
    const Vec3 x3c = mul_t(Rc, to_world(s_, p_, c.mesh, c.opposite) - tc) - xc;
    const double mi[2] = {pr.du[0] * x3c.x + pr.du[2] * x3c.z, pr.dv[1] * x3c.y + pr.dv[2] * x3c.z};
    const double tx = c.ub[0] - c.ua[0], ty = c.ub[1] - c.ua[1], tl = std::hypot(tx, ty);
    const double side = (ty * mi[0] - tx * mi[1]) / tl;
    if (!(std::fabs(side) > 0)) return false;
    const double sgn = side > 0 ? -1.0 : 1.0;
    out.nu[0] = sgn * ty / tl;
    out.nu[1] = -sgn * tx / tl;
    const SkipFaces own = c.own_faces();
    const double gap = depth_gap(tc, xw, c.feature);
    const double world_per_px = xc.z / std::min(c_.intr.fx, c_.intr.fy);
    auto ray_outside = [&](double px) {  // through the image point px pixels outside; unit camera depth
        return mul(Rc, camera_ray_dir(c_.intr, out.u + px * out.nu[0], out.v + px * out.nu[1]));
    };
    // Is the edge point itself hidden (a segment to it), and what lies beyond it just outside the
    // silhouette? One ray just outside cannot tell both: near a silhouette it grazes the mesh's own
    // faces beside the edge, which then hid points that were visible (on the bunny before a wall, a
    // y-gradient 2.6x its finite differences: test_boundary_terms.py).
    if (hidden(top, tc, xw, gap, own)) return false;
    const double shadow_offsets = kOutsideShadowOffsets * s_.shadow_offset(xw);
    Vec3 dir = ray_outside(kOutsideFloat * (max_abs(tc) + max_abs(xw)) / world_per_px);  // see kOutsideFloat
    SingleHit h = first_hit_except(top, tc, dir, xc.z + gap, INFINITY, own);
    if (h.hit && h.t - xc.z < shadow_offsets) {  // B touches F: see kOutsideShadowOffsets
        dir = ray_outside(std::clamp(shadow_offsets / world_per_px, kOutsidePx, kOutsideMaxPx));
        h = first_hit_except(top, tc, dir, xc.z + gap, INFINITY, own);
    }
    if (!h.hit) return false;  // background behind: A_B - b = 0
    Vec3 xwB, nwB;
    if (!make_hit_record(top, s_, p_, h.mesh, h.face, h.b1, h.b2, dir, out.back, xwB, nwB)) return false;
    out.back.visible = light_visibility(top, s_, p_, c_.look.of(out.back.mesh), out.back, xwB, nwB);
    const SampleEval eB = evaluate_sample(out.back, c_, true);
    if (!eB.valid || !differs_from_background(eB, c_)) return false;
    out.front.x_rest = x;
    out.front.n_rest = Vec3{};
    out.front.mesh = c.mesh;
    out.weight = primary_->weight / c.share;
    return true;
}

void BoundaryTerms::plan_intersections() {
    std::vector<IntersectionSegment> segs = intersection_segments(top_, s_, p_, s_.intersection_pairs);
    std::vector<Candidate> cands;
    for (size_t i = 0; i < segs.size(); ++i) {
        Candidate c;
        c.mesh = segs[i].mesh[0];
        c.edge = static_cast<int64_t>(i);
        c.a = segs[i].a;
        c.b = segs[i].b;
        const double znear = std::min(s_.ray_eps(segs[i].mesh[0]), s_.ray_eps(segs[i].mesh[1]));
        if (frame_in_image(c_, segs[i].a, segs[i].b, znear, c)) cands.push_back(c);
    }
    double length = 0;
    for (const Candidate& c : cands) length += c.weight;
    intersection_->segments = std::move(segs);
    intersection_->stratify(std::move(cands), s_.edge_spp * length, mix64(s_.seed ^ kIntersectionStream));
}

bool BoundaryTerms::make_intersection(int64_t k, IntersectionSample& out) const {
    const Mat3& Rc = c_.Rc;
    const Vec3& tc = c_.tc;
    double local;
    const Candidate& c = intersection_->cands[intersection_->strata.locate(k, intersection_->key, local)];
    const IntersectionSegment& seg = intersection_->segments[c.edge];
    const double lam = image_point(c, local, out.u, out.v);
    const Vec3 q = c.a + lam * (c.b - c.a);
    SkipFaces both;
    Vec3 nc[2];  // unit face normals, camera frame
    for (int i = 0; i < 2; ++i) {
        both.mesh[i] = seg.mesh[i];
        both.face[i] = seg.face[i];
        Vec3 x, n;
        top_.mesh(seg.mesh[i]).surface(seg.face[i], 0, 0, x, n);
        const double len = length(n);
        if (!(len > 0)) return false;
        nc[i] = mul_t(Rc, mul(p_.mesh_R(seg.mesh[i]), (1.0 / len) * n));
    }
    const double feature = length(seg.b - seg.a);
    if (hidden(top_, tc, q, depth_gap(tc, q, feature), both)) return false;
    // which surface is in front on either side of the curve, from their planes
    const Vec3 qc = mul_t(Rc, q - tc);
    const double tx = c.ub[0] - c.ua[0], ty = c.ub[1] - c.ua[1], tl = std::hypot(tx, ty);
    if (!(tl > 0)) return false;
    const double nu0[2] = {-ty / tl, tx / tl};
    auto depth_on = [&](int i, double sgn, double off) {  // ray parameter to surface i through u + sgn off nu0
        const Vec3 r = camera_ray_dir(c_.intr, out.u + sgn * off * nu0[0], out.v + sgn * off * nu0[1]);
        return dot(nc[i], qc) / dot(nc[i], r);
    };
    const bool a_plus = depth_on(0, 1, kOutsidePx) < depth_on(1, 1, kOutsidePx);
    const bool a_minus = depth_on(0, -1, kOutsidePx) < depth_on(1, -1, kOutsidePx);
    if (a_plus == a_minus) return false;  // edge-on or degenerate: no side is clearly in front
    const double sgn = a_plus ? -1.0 : 1.0;  // nu points out of A's side
    out.nu[0] = sgn * nu0[0];
    out.nu[1] = sgn * nu0[1];
    // Each surface's value just on its visible side of the curve: a point in
    // its plane, off the curve toward the camera's side of the other plane, far
    // enough that its shadow ray (offset along its normal) starts outside the other mesh.
    const Vec3 nw[2] = {mul(Rc, nc[0]), mul(Rc, nc[1])};
    const Vec3 tangent = cross(nw[0], nw[1]);
    const double sin_angle = length(tangent);
    if (!(sin_angle > 1e-6)) return false;
    const double eps = s_.shadow_offset(q);
    // Within eps / sin of the curve the lifted shadow origins lie inside the other mesh: the image is
    // dark there on both sides, and its jumps are at that band's edges, which move with the curve.
    // Far from the origin the band outgrows a quarter of the segment: the sides are then taken just
    // outside it (else both read dark and the sample gives nothing: the sunk sphere 600 units out
    // read half its finite differences).
    const double band = (std::fabs(dot(nw[0], nw[1])) + kBandMargin) * eps / sin_angle;
    const double off = std::max(std::min(kSideOffsets * eps / std::max(sin_angle, 0.1), 0.25 * feature), band);
    bool contributes = false;
    for (int i = 0; i < 2; ++i) {
        const Vec3& other = nw[1 - i];
        Vec3 m = cross(tangent, nw[i]);  // in plane i, across the curve
        if (dot(m, other) * dot(other, tc - q) < 0) m = -m;
        const Vec3 x = q + (off / length(m)) * m;
        if (!surface_record(top_, c_, seg.mesh[i], seg.face[i], x, tc, out.side[i])) return false;
        const SampleEval e = evaluate_sample(out.side[i], c_, true);
        if (!e.valid) return false;
        contributes |= differs_from_background(e, c_);
    }
    out.weight = intersection_->weight;
    return contributes;
}

void BoundaryTerms::plan_shadows() {
    const TopLevel& top = top_;
    shadow_light_.resize(static_cast<size_t>(p_.num_lights) * top.num_meshes());
    for (int l = 0; l < p_.num_lights; ++l) {
        const LightKind kind = s_.light_kind[l];
        if (kind == LightKind::Ambient) continue;  // no shadows
        Vec3* lights = &shadow_light_[static_cast<size_t>(l) * top.num_meshes()];
        std::vector<Candidate> cands;
        std::vector<std::array<Vec3, 2>> ends;
        double budget = 0;  // rough image length of the shadow edges: the occluder's edges seen from the camera
        for (int m = 0; m < top.num_meshes(); ++m) {
            if (!Settings::selected(s_.shadow_meshes, m)) continue;
            const MeshEdges& E = top.mesh(m).edges();
            const Mat3 R = p_.mesh_R(m);
            const Vec3 lv = lights[m] = nudged_light(kind, p_.light_v(l), s_, p_, m, E);
            const Vec3 eye = to_rest(s_, p_, m, lv), along = mul_t(R, lv);  // the light in the rest frame
            const Vec3 eye_c = eye - E.centre;
            const bool point = kind == LightKind::Point;
            for_each_contour(E, point ? eye_c : along, point, [&](int64_t e, int inside) {
                Candidate c;
                c.inside = inside;
                c.mesh = m;
                c.light = l;
                c.edge = e;
                c.a = E.end(e, 0);
                c.b = E.end(e, 1);
                const Vec3 mid = 0.5 * (c.a + c.b), ab = c.b - c.a;
                const Vec3 ray = point ? mid - eye : along;  // from the light through the edge
                const double rl = length(ray);
                if (!(rl > 0)) return;
                const Vec3 perp = ab - (dot(ab, ray) / (rl * rl)) * ray;
                const double lp = length(perp);
                // samples in proportion to the angle the edge subtends at a point light,
                // to its width across the rays of a directional one
                c.weight = point ? lp / rl : lp;
                if (!(c.weight > 0) || !std::isfinite(c.weight)) return;
                const double cam_dist = std::max(length(to_world(s_, p_, m, mid) - c_.tc), s_.ray_eps(m));
                budget += lp * c_.intr.fx / cam_dist;
                c.take_neighbours(E);
                cands.push_back(c);
                ends.push_back({to_world(s_, p_, m, c.a), to_world(s_, p_, m, c.b)});
            });
        }
        drop_coincident(cands, ends);
        shadow_[l]->cands = std::move(cands);  // stratified by guide_shadows
        shadow_[l]->samples = kShadowOversampling * s_.edge_spp * budget;
    }
}

void BoundaryTerms::guide_shadows() {
    for (int l = 0; l < static_cast<int>(shadow_.size()); ++l) {
        EdgePlan& plan = *shadow_[l];
        const int64_t n = static_cast<int64_t>(plan.cands.size());
        const std::vector<char> counts = tried_in_parallel(n, s_.threads, poll_, [&](int64_t i) {
            ShadowEdgeSample probe;
            return shadow_sample(l, static_cast<size_t>(i), 0.5, probe);
        });
        double before = 0;
        for (const Candidate& c : plan.cands) before += c.weight;
        // the edges whose midpoint failed and whose samples at the floor could pay for two end tries
        const double per_weight = before > 0 ? plan.samples / before : 0.0;
        std::vector<int64_t> retry;
        for (int64_t i = 0; i < n; ++i)
            if (!counts[i] && per_weight * plan.cands[i].weight * (kShadowPilotFloor - s_.edge_end_floor) > 2.0)
                retry.push_back(i);
        const std::vector<char> ends =
            tried_in_parallel(static_cast<int64_t>(retry.size()), s_.threads, poll_, [&](int64_t j) {
                ShadowEdgeSample probe;
                const size_t i = static_cast<size_t>(retry[j]);
                return shadow_sample(l, i, kEndInset, probe) || shadow_sample(l, i, 1 - kEndInset, probe);
            });
        std::vector<double> share(n, 1.0);  // of its weight, per edge
        for (int64_t i = 0; i < n; ++i)
            if (!counts[i]) share[i] = kShadowPilotFloor;
        for (size_t j = 0; j < retry.size(); ++j)
            if (!ends[j]) share[retry[j]] = s_.edge_end_floor;
        std::vector<Candidate> cands = std::move(plan.cands);
        double after = 0;
        for (int64_t i = 0; i < n; ++i) {
            if (share[i] < 1) cands[i].weight *= share[i];
            after += cands[i].weight;
        }
        // the same samples per unit of weight as without the pilot: edges that count keep their share
        plan.stratify(std::move(cands), before > 0 ? plan.samples * (after / before) : 0.0,
                      mix64(s_.seed ^ kShadowStream ^ mix64(static_cast<uint64_t>(l))));
    }
}

bool BoundaryTerms::make_shadow(int light, int64_t k, ShadowEdgeSample& out) const {
    const EdgePlan& plan = *shadow_[light];
    const Strata& strata = plan.strata;
    double lam;
    const size_t i = strata.locate(k, plan.key, lam);
    out.weight = strata.total / (static_cast<double>(strata.count) * plan.cands[i].weight);
    return shadow_sample(light, i, lam, out);
}

bool BoundaryTerms::shadow_sample(int light, size_t cand, double lam, ShadowEdgeSample& out) const {
    const Candidate& c = shadow_[light]->cands[cand];
    const TopLevel& top = top_;
    const Vec3& tc = c_.tc;
    const LightKind kind = s_.light_kind[light];
    const Vec3 lv = shadow_light_[static_cast<size_t>(light) * top.num_meshes() + c.mesh];
    out.light = light;
    out.occluder = c.mesh;
    out.e_rest = c.a + lam * (c.b - c.a);
    out.edge_rest = c.b - c.a;
    out.inward_rest = c.opposite - out.e_rest;
    const SkipFaces own = c.own_faces();
    const double feature = length(out.edge_rest);
    const Vec3 ew = to_world(s_, p_, c.mesh, out.e_rest);
    // the ray from the light to the edge point, and where it starts
    const double dl = length(lv);
    if (kind == LightKind::Directional && !(dl > 0)) return false;
    const Vec3 ray = kind == LightKind::Point ? ew - lv : (1.0 / dl) * lv;
    const double dist = length(ray);
    if (!(dist > 0)) return false;
    // (a point light's ray past the edge, below, also tells whether the edge itself is lit)
    if (kind == LightKind::Directional && first_hit_except(top, ew, -ray, depth_gap(ew, ew, feature), INFINITY, own).hit)
        return false;  // the edge is itself in shadow
    // Pass just outside the occluder: offset normal to the plane of the light
    // and the edge (the shadow boundary's plane), away from the covered side.
    const Mat3 Ro = p_.mesh_R(c.mesh);
    Vec3 side = cross((1.0 / dist) * ray, mul(Ro, out.edge_rest));
    const double sl = length(side);
    if (!(sl > 0)) return false;
    side = (1.0 / sl) * side;
    const double inward = dot(side, mul(Ro, out.inward_rest));
    if (inward == 0) return false;
    const double toward = inward > 0 ? 1.0 : -1.0;
    const double offset = kOutsideFloat * (max_abs(ew) + (kind == LightKind::Point ? dist : 0.0));
    const double gap = depth_gap(kind == LightKind::Point ? lv : ew, ew, feature);
    SingleHit h;
    Vec3 origin, dir;
    if (kind == LightKind::Point) {
        // one ray from the light passing just outside the edge: a hit before it puts the edge itself in shadow
        origin = lv;
        dir = ray - (toward * offset) * side;
        if (!first_hit_past_edge(top, origin, dir, dist > gap ? 1 - gap / dist : 0.0, 1 + gap / dist, own, h))
            return false;
    } else {
        origin = ew - (toward * offset) * side;
        dir = ray;
        h = first_hit_except(top, origin, dir, gap, INFINITY, own);
    }
    if (!h.hit) return false;
    const Vec3 y_approx = origin + h.t * dir;
    Vec3 xw, nw;
    if (!make_hit_record(top, s_, p_, h.mesh, h.face, h.b1, h.b2, y_approx - tc, out.receiver, xw, nw))
        return false;
    if (!on_rendered_shadow_edge(top, s_, p_, c_.look.of(h.mesh), origin, -1.0 * dir, out.receiver, xw, nw))
        return false;  // no moving shadow edge in the image there
    const ShadowGeometry g = shadow_geometry(out, c_);
    if (!g.ok) return false;  // the light and the camera on opposite sides of the receiver
    const Projection& pr = g.rec.proj;
    const double r = s_.filter.radius;  // beyond the filter's reach of the image: no pixel sees it
    if (!(pr.u > 0.5 - r && pr.u < s_.width - 0.5 + r && pr.v > 0.5 - r && pr.v < s_.height - 0.5 + r))
        return false;
    SkipFaces receiver;
    receiver.mesh[0] = static_cast<int>(h.mesh);
    receiver.face[0] = out.receiver.face;
    if (hidden(top, tc, xw, depth_gap(tc, xw, feature), receiver)) return false;  // the lit side must be visible
    // and so must the shadowed side: a shadow hidden behind its own occluder (a
    // light beside the camera) is no boundary in the image, the occlusion term covers it
    const Vec3 origin_in = kind == LightKind::Point ? lv : ew + (toward * offset) * side;
    const Vec3 dir_in = kind == LightKind::Point ? ray + (toward * offset) * side : ray;
    const double t_in = dot(nw, xw - origin_in) / dot(nw, dir_in), t_out = dot(nw, xw - origin) / dot(nw, dir);
    if (!(t_in > 0) || !std::isfinite(t_in) || !std::isfinite(t_out)) return false;
    // the two rays' gap on the face's plane, taken across the edge where the image shows it
    const Vec3 y_in = xw + (origin_in + t_in * dir_in) - (origin + t_out * dir);
    return !hidden(top, tc, y_in, depth_gap(tc, y_in, feature), receiver);
}

template <class Consume>
void BoundaryTerms::for_each_primary(Consume&& consume) const {
    stream_samples<PrimaryEdgeSample>(
        primary_->strata.count, s_.threads, poll_, [&](int64_t k, PrimaryEdgeSample& out) { return make_primary(k, out); },
        consume);
}

template <class Consume>
void BoundaryTerms::for_each_intersection(Consume&& consume) const {
    stream_samples<IntersectionSample>(
        intersection_->strata.count, s_.threads, poll_,
        [&](int64_t k, IntersectionSample& out) { return make_intersection(k, out); }, consume);
}

template <class Consume>
void BoundaryTerms::for_each_shadow(Consume&& consume) const {
    for (int l = 0; l < static_cast<int>(shadow_.size()); ++l)
        stream_samples<ShadowEdgeSample>(
            shadow_[l]->strata.count, s_.threads, poll_,
            [&](int64_t k, ShadowEdgeSample& out) { return make_shadow(l, k, out); }, consume);
}

EdgeCounts BoundaryTerms::counts() const {
    EdgeCounts c;
    c.primary_edges = static_cast<int64_t>(primary_->cands.size());
    c.primary_samples = primary_->strata.count;
    c.intersection_segments = static_cast<int64_t>(intersection_->segments.size());
    c.intersection_samples = intersection_->strata.count;
    for (const auto& plan : shadow_) {
        c.shadow_edges += static_cast<int64_t>(plan->cands.size());
        c.shadow_samples += plan->strata.count;
    }
    for_each_primary([&](const PrimaryEdgeSample&) { ++c.primary_kept; });
    for_each_intersection([&](const IntersectionSample&) { ++c.intersection_kept; });
    for_each_shadow([&](const ShadowEdgeSample&) { ++c.shadow_kept; });
    return c;
}

void BoundaryTerms::add_gradient(const double* grad_image, ParamSet& out) const {
    // Accumulated serially in sample order: deterministic, and cheap next to the tracing.
    const int C = s_.channels.count, W = s_.width, H = s_.height, v = c_.view;
    for_each_primary([&](const PrimaryEdgeSample& q) {
        const SampleEval eF = evaluate_sample(q.front, c_, true), eB = evaluate_sample(q.back, c_, true);
        if (!eF.valid || !eB.valid) return;
        const Gathered g = gather(Footprint(s_.filter, q.u, q.v), grad_image, W, H, C, false);
        double f = 0;
        for (int ch = 0; ch < C; ++ch) f -= q.weight * g.G[ch] * (eB.value[ch] - c_.background(ch));
        if (f == 0) return;
        const double fu = f * q.nu[0], fv = f * q.nu[1];
        const Projection &pf = eF.proj, &pb = eB.proj;
        const Vec3 dF{fu * pf.du[0], fv * pf.dv[1], fu * pf.du[2] + fv * pf.dv[2]};
        const Vec3 dB{-fu * pb.du[0], -fv * pb.dv[1], -(fu * pb.du[2] + fv * pb.dv[2])};
        add_point_gradient(p_, v, q.front.mesh, eF.y, eF.xw, Vec3{}, dF, out);
        add_point_gradient(p_, v, q.back.mesh, eB.y, eB.xw, Vec3{}, dB, out);
    });
    for_each_intersection([&](const IntersectionSample& q) {
        const IntersectionGeometry g = intersection_geometry(q, c_);
        if (!g.ok) return;
        const Gathered gg = gather(Footprint(s_.filter, q.u, q.v), grad_image, W, H, C, false);
        double S[2] = {0, 0};  // sum_c w G_c (A_c - b_c) on each side
        for (int i = 0; i < 2; ++i)
            for (int ch = 0; ch < C; ++ch) S[i] += q.weight * gg.G[ch] * (g.e[i].value[ch] - c_.background(ch));
        // integrand (S_A - S_B) (kappa_A n_A.v_A + kappa_B n_B.v_B) - S_A phi.v_A + S_B phi.v_B
        const Vec3 fA = ((S[0] - S[1]) * g.kappa[0]) * g.e[0].nc + (-S[0]) * g.phi;
        const Vec3 fB = ((S[0] - S[1]) * g.kappa[1]) * g.e[1].nc + S[1] * g.phi;
        add_point_gradient(p_, v, q.side[0].mesh, g.e[0].y, g.e[0].xw, Vec3{}, fA, out);
        add_point_gradient(p_, v, q.side[1].mesh, g.e[1].y, g.e[1].xw, Vec3{}, fB, out);
    });
    for_each_shadow([&](const ShadowEdgeSample& q) {
        const ShadowGeometry g = shadow_geometry(q, c_);
        if (!g.ok) return;
        const Gathered gg = gather(Footprint(s_.filter, g.rec.proj.u, g.rec.proj.v), grad_image, W, H, C, false);
        const double k = q.weight * g.sign * (gg.G[0] * g.dL[0] + gg.G[1] * g.dL[1] + gg.G[2] * g.dL[2]);
        if (k == 0) return;
        // contribution k * cross(D pi delta, t_img) = Q . delta, delta = P_d w
        const Vec3 Q = (k * g.t_img[1]) * g.du_w + (-k * g.t_img[0]) * g.dv_w;
        const Vec3 r = g.project_on_receiver_t(Q);  // P_d^T Q
        const LightKind kind = s_.light_kind[q.light];
        if (kind == LightKind::Point) {
            for (int i = 0; i < 3; ++i) out.light_vec[3 * q.light + i] += (1 - g.s) * r[i];
        } else {  // adjoint of light_shift: s / |w| (I - d d^T)
            const double len = length(p_.light_v(q.light));
            const Vec3 adj = (g.s / len) * (r - dot(r, g.d) * g.d);
            for (int i = 0; i < 3; ++i) out.light_vec[3 * q.light + i] += adj[i];
        }
        add_point_gradient(p_, v, q.occluder, q.e_rest - pivot_of(s_, q.occluder), g.e_w, g.e_coef * r, Vec3{}, out);
        add_point_gradient(p_, v, q.receiver.mesh, g.rec.y, g.rec.xw, -r, Vec3{}, out);
    });
}

void BoundaryTerms::add_tangent(const ParamSet& d, double* image) const {
    const int C = s_.channels.count, v = c_.view;
    const ImageView view{image, s_.width, 0, s_.height, C};
    double value[Channels::kMax];
    for_each_primary([&](const PrimaryEdgeSample& q) {
        const SampleEval eF = evaluate_sample(q.front, c_, true), eB = evaluate_sample(q.back, c_, true);
        if (!eF.valid || !eB.valid) return;
        const Vec3 vF = point_motion(p_, d, v, q.front.mesh, eF.y, Vec3{}, eF.xw, Vec3{}).dxc;
        const Vec3 vB = point_motion(p_, d, v, q.back.mesh, eB.y, Vec3{}, eB.xw, Vec3{}).dxc;
        const Projection &pf = eF.proj, &pb = eB.proj;
        const double du = (pf.du[0] * vF.x + pf.du[2] * vF.z) - (pb.du[0] * vB.x + pb.du[2] * vB.z);
        const double dv = (pf.dv[1] * vF.y + pf.dv[2] * vF.z) - (pb.dv[1] * vB.y + pb.dv[2] * vB.z);
        const double vn = q.nu[0] * du + q.nu[1] * dv;
        for (int ch = 0; ch < C; ++ch) value[ch] = -q.weight * (eB.value[ch] - c_.background(ch)) * vn;
        splat_values(Footprint(s_.filter, q.u, q.v), value, view);
    });
    for_each_intersection([&](const IntersectionSample& q) {
        const IntersectionGeometry g = intersection_geometry(q, c_);
        if (!g.ok) return;
        Vec3 vel[2];
        for (int i = 0; i < 2; ++i)
            vel[i] = point_motion(p_, d, v, q.side[i].mesh, g.e[i].y, Vec3{}, g.e[i].xw, Vec3{}).dxc;
        const double curve = g.kappa[0] * dot(g.e[0].nc, vel[0]) + g.kappa[1] * dot(g.e[1].nc, vel[1]);
        const double pa = dot(g.phi, vel[0]), pb = dot(g.phi, vel[1]);
        for (int ch = 0; ch < C; ++ch) {
            const double dA = g.e[0].value[ch] - c_.background(ch), dB = g.e[1].value[ch] - c_.background(ch);
            value[ch] = q.weight * ((dA - dB) * curve - dA * pa + dB * pb);
        }
        splat_values(Footprint(s_.filter, q.u, q.v), value, view);
    });
    for_each_shadow([&](const ShadowEdgeSample& q) {
        const ShadowGeometry g = shadow_geometry(q, c_);
        if (!g.ok) return;
        const LightKind kind = s_.light_kind[q.light];
        const Vec3 de = world_velocity(d, q.occluder, q.e_rest - pivot_of(s_, q.occluder));
        const Vec3 dy = world_velocity(d, q.receiver.mesh, g.rec.y);
        const Vec3 shift = light_shift(g, kind, p_.light_v(q.light), d.light_v(q.light));
        const Vec3 delta = g.project_on_receiver(shift + g.e_coef * de - dy);
        const double a0 = dot(g.du_w, delta), a1 = dot(g.dv_w, delta);
        const double val = q.weight * g.sign * (a0 * g.t_img[1] - a1 * g.t_img[0]);
        for (int ch = 0; ch < C; ++ch) value[ch] = ch < 3 ? g.dL[ch] * val : 0.0;
        splat_values(Footprint(s_.filter, g.rec.proj.u, g.rec.proj.v), value, view);
    });
}

}  // namespace tigd
