#include "integrator.h"

#include <cmath>
#include <limits>
#include <numeric>

#include "boundary_terms.h"
#include "hit_record.h"
#include "ray_packet.h"
#include "sample_eval.h"
#include "sampler.h"

namespace tigd {

namespace {
constexpr int kBandRows = 8;   // rows of samples per task
constexpr int kPacket = 4;     // 4x4 pixels per packet of 16 rays
constexpr int kRecordChunk = 4096;

ParamSet zeros_like(const ParamSet& p) {
    ParamSet z;
    z.resize(p.num_meshes, p.num_lights);
    return z;
}

// Fills a packet of primary rays from the camera centre through (us, vs).
void make_primary_packet(const Settings& s, const Mat3& Rc, const Vec3& tc, const double* us, const double* vs,
                         RTCRayHit16& rh, Vec3* dirs) {
    for (int i = 0; i < 16; ++i) {
        dirs[i] = mul(Rc, camera_ray_dir(s.intr, us[i], vs[i]));
        set_hit_lane(rh, i, tc, dirs[i]);
    }
}

}  // namespace

Integrator::Integrator(const std::vector<std::shared_ptr<MeshBVH>>& meshes, const Settings& settings,
                       const ParamSet& params)
    : s_(settings), p_(params), top_(new TopLevel(meshes, params, settings.pivots)), band_px_(settings.filter.band()) {}

int Integrator::num_bands() const {
    const int rows = s_.intr.height + 2 * band_px_;
    return (rows + kBandRows - 1) / kBandRows;
}

// Each task splats into a private strip of rows [rows[k].first, rows[k].second);
// every pixel is then base + the strips that cover it, added in task order: no
// locks, no barrier between tasks, and the same sum on any thread count.
// `rows` must be sorted by first row (bands, and chunks of band-ordered records, are).
void splat_strips(const Settings& s, const std::vector<std::pair<int, int>>& rows, const double base[3],
                  const std::function<void(int, const ImageView&)>& f, const Poll& poll, ImageOut out) {
    const int n = static_cast<int>(rows.size()), W = s.intr.width, H = s.intr.height;
    std::vector<ImageView> strips(n);
    std::vector<std::vector<double>> storage(n);
    for (int k = 0; k < n; ++k) {
        const int row0 = std::max(0, rows[k].first), row1 = std::min(H, rows[k].second);
        strips[k] = ImageView{nullptr, W, row0, std::max(row0, row1)};
    }
    parallel_for(
        n, s.threads,
        [&](int k) {
            storage[k].assign(static_cast<size_t>(strips[k].row1 - strips[k].row0) * W * 3, 0.0);
            strips[k].data = storage[k].data();
            f(k, strips[k]);
        },
        poll);
    const size_t row_len = static_cast<size_t>(W) * 3;
    std::vector<double> acc(row_len);
    for (int row = 0, first = 0; row < H; ++row) {
        while (first < n && strips[first].row1 <= row) ++first;  // a finished prefix
        for (size_t i = 0; i < row_len; ++i) acc[i] = base[i % 3];
        for (int k = first; k < n && strips[k].row0 <= row; ++k) {
            if (row >= strips[k].row1) continue;
            const double* src = strips[k].pixel(row, 0);
            for (size_t i = 0; i < row_len; ++i) acc[i] += src[i];
        }
        if (out.f64) std::copy(acc.begin(), acc.end(), out.f64 + row * row_len);
        if (out.f32)
            for (size_t i = 0; i < row_len; ++i) out.f32[row * row_len + i] = static_cast<float>(acc[i]);
    }
}

void Integrator::splat_bands(const double base[3], const std::function<void(int, const ImageView&)>& f,
                             const Poll& poll, ImageOut out) const {
    // a band's samples reach its rows plus the filter's reach
    std::vector<std::pair<int, int>> rows(num_bands());
    for (int k = 0; k < num_bands(); ++k) {
        const int y0 = -band_px_ + k * kBandRows;
        rows[k] = {y0 - band_px_, y0 + kBandRows + band_px_};
    }
    splat_strips(s_, rows, base, f, poll, out);
}

template <bool kStoreDensity, class Consume>
void Integrator::trace_packet(const int* valid, const double* us, const double* vs, PacketScratch& scratch,
                              Consume&& consume) const {
    const Mat3 Rc = p_.camera_R();
    const Vec3 tc = p_.camera_t();
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
    RTCRayHit16 rh;
    Vec3 dirs[16];
    make_primary_packet(s_, Rc, tc, us, vs, rh, dirs);
    rtcIntersect16(valid, top_->scene(), &ctx, &rh);

    // per-band scratch (see trace_band): no per-packet zeroing of these arrays
    HitRecord* rec = scratch.rec;
    Vec3* xw = scratch.xw;
    Vec3* nw = scratch.nw;
    int* hit = scratch.hit;
    for (int i = 0; i < 16; ++i) {
        hit[i] = 0;
        if (!valid[i] || rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) continue;
        const unsigned m = rh.hit.instID[0][i];
        Vec3 xwi, nwi;
        if (!make_hit_record(*top_, s_, p_, m, rh.hit.primID[i], rh.hit.u[i], rh.hit.v[i], dirs[i], rec[i], xwi, nwi))
            continue;  // degenerate face: treated as a miss
        if (kStoreDensity) {  // evaluate_sample checks the projection of the others
            const Vec3 xc = mul_t(Rc, xwi - tc), nc = mul_t(Rc, nwi);
            const Projection pr = project(s_.intr, xc, nc, s_.grazing_cos);
            if (!pr.valid) continue;
            rec[i].logJ0 = log_area_jacobian(s_.intr, xc, nc, pr, s_.grazing_cos);
            if (!std::isfinite(rec[i].logJ0)) continue;
        }
        xw[i] = xwi;
        nw[i] = nwi;
        hit[i] = -1;
    }

    for (int l = 0; l < p_.num_lights; ++l) {
        const Vec3 lp = p_.light_p(l);
        RTCRay16 sr;
        alignas(64) int svalid[16];
        bool any = false;
        for (int i = 0; i < 16; ++i) {
            svalid[i] = 0;
            if (!hit[i]) continue;
            const Vec3 d = lp - xw[i];
            if (!(dot(nw[i], d) > 0)) continue;  // light behind the surface: no contribution, no ray
            const Vec3 o = shadow_origin(s_, rec[i].mesh, xw[i], nw[i]);
            set_shadow_lane(sr, i, o, lp - o);
            svalid[i] = -1;
            any = true;
        }
        if (!any) continue;
        RTCIntersectContext sctx;
        rtcInitIntersectContext(&sctx);
        rtcOccluded16(svalid, top_->scene(), &sctx, &sr);
        for (int i = 0; i < 16; ++i)
            if (svalid[i] && sr.tfar[i] >= 0) rec[i].visible |= (uint64_t{1} << l);
    }
    for (int i = 0; i < 16; ++i)
        if (hit[i]) consume(rec[i]);
}

template <bool kStoreDensity, class Consume>
void Integrator::trace_band(int band, Consume&& consume) const {
    PacketScratch scratch;
    for_each_packet(band, [&](const int* valid, const double* us, const double* vs) {
        trace_packet<kStoreDensity>(valid, us, vs, scratch, consume);
    });
}

template <class PacketFn>
void Integrator::for_each_packet(int band, PacketFn&& fn) const {
    const int b = band_px_;
    const int x0 = -b, x1 = s_.intr.width + b;
    const int y0 = -b + band * kBandRows;
    const int y1 = std::min(y0 + kBandRows, s_.intr.height + b);
    const uint64_t ext_w = static_cast<uint64_t>(x1 - x0);
    alignas(64) int valid[16];
    double us[16], vs[16];
    PixelShift shifts[16];
    for (int by = y0; by < y1; by += kPacket) {
        for (int bx = x0; bx < x1; bx += kPacket) {
            for (int i = 0; i < 16; ++i) {
                const int px = bx + i % kPacket, py = by + i / kPacket;
                valid[i] = (px < x1 && py < y1) ? -1 : 0;
                shifts[i] = pixel_shift(s_.seed, static_cast<uint64_t>(py + b) * ext_w + static_cast<uint64_t>(px + b));
            }
            for (int s = 0; s < s_.spp; ++s) {
                for (int i = 0; i < 16; ++i) {
                    double ox, oy;
                    pixel_sample(shifts[i], static_cast<uint32_t>(s), ox, oy);
                    us[i] = bx + i % kPacket + ox;
                    vs[i] = by + i / kPacket + oy;
                }
                fn(valid, us, vs);
            }
        }
    }
}

template <class Consume>
void Integrator::band_hits(int band, const SampleCache* cache, Consume&& consume) const {
    if (cache && cache->has(band)) {
        cache->band(band).for_each(consume);
    } else {
        trace_band<false>(band, consume);
    }
}

void Integrator::image(const Poll& poll, SampleCache* keep, ImageOut out) const {
    const double w = 1.0 / s_.spp;
    // Misses contribute W (b - b) = 0: the constant background is a control
    // variate, so a constant background is exact in every pixel, and the
    // image is b + sum_i W (L_i - b) / spp, still linear and unbiased.
    splat_bands(
        s_.background,
        [&](int band, const ImageView& strip) {
            HitList hits;
            bool keeping = keep != nullptr;
            trace_band<false>(band, [&](const HitRecord& r) {
                if (keeping && hits.needs_block()) {
                    if (HitRecord* block = keep->take_block()) {
                        hits.add_block(block);
                    } else {  // budget spent: this band will be re-traced
                        keep->give_back(hits);
                        keeping = false;
                    }
                }
                if (keeping) hits.push_back(r);
                splat_primal(evaluate_sample(r, s_, p_, true), s_, w, strip);
            });
            if (keeping) keep->keep(band, std::move(hits));
        },
        poll, out);
}

std::vector<double> Integrator::tangent(const ParamSet& d, const Poll& poll, const SampleCache* cache) const {
    std::vector<double> img(static_cast<size_t>(s_.intr.width) * s_.intr.height * 3);
    const double w = 1.0 / s_.spp;
    const double zero[3] = {0, 0, 0};
    splat_bands(
        zero,
        [&](int band, const ImageView& strip) {
            band_hits(band, cache, [&](const HitRecord& r) {
                splat_tangent(evaluate_sample(r, s_, p_, true), r, s_, p_, d, w, strip);
            });
        },
        poll, ImageOut{img.data(), nullptr});
    if (s_.primary_edges || s_.shadow_edges) BoundaryTerms(*top_, s_, p_, poll).add_tangent(d, img.data());
    return img;
}

ParamSet Integrator::gradient(const double* grad_image, const Poll& poll, const SampleCache* cache) const {
    const int n = num_bands();
    std::vector<ParamSet> partial(n, zeros_like(p_));
    const double w = 1.0 / s_.spp;
    parallel_for(
        n, s_.threads,
        [&](int band) {
            // accumulate in a task-local set: neighbouring entries of `partial`
            // share cache lines, and two threads writing them would thrash
            ParamSet acc = zeros_like(p_);
            band_hits(band, cache, [&](const HitRecord& r) {
                accumulate_gradient(evaluate_sample(r, s_, p_, true), r, s_, p_, w, grad_image, acc);
            });
            partial[band] = std::move(acc);
        },
        poll);
    ParamSet total = zeros_like(p_);
    for (const ParamSet& g : partial) total.accumulate(g);  // fixed order: deterministic
    if (s_.primary_edges || s_.shadow_edges) BoundaryTerms(*top_, s_, p_, poll).add_gradient(grad_image, total);
    return total;
}

EdgeCounts Integrator::edge_counts(const Poll& poll) const { return BoundaryTerms(*top_, s_, p_, poll).counts(); }

std::vector<HitRecord> Integrator::records(const Poll& poll) const {
    const int n = num_bands();
    std::vector<std::vector<HitRecord>> per_band(n);
    parallel_for(
        n, s_.threads, [&](int band) { trace_band<true>(band, [&](const HitRecord& r) { per_band[band].push_back(r); }); },
        poll);
    size_t total = 0;
    for (const auto& v : per_band) total += v.size();
    std::vector<HitRecord> out;
    out.reserve(total);
    for (const auto& v : per_band) out.insert(out.end(), v.begin(), v.end());
    return out;
}

int64_t Integrator::rays_only(const Poll& poll) const {
    // The rays of trace_packet, with shadow rays sent from the hit (org + t dir)
    // where the face looks toward the light; nothing else.
    const int n = num_bands();
    std::vector<int64_t> counts(n, 0);
    const Mat3 Rc = p_.camera_R();
    const Vec3 tc = p_.camera_t();
    parallel_for(
        n, s_.threads,
        [&](int band) {
            RTCIntersectContext ctx;
            rtcInitIntersectContext(&ctx);
            ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
            for_each_packet(band, [&](const int* valid, const double* us, const double* vs) {
                RTCRayHit16 rh;
                Vec3 dirs[16];
                make_primary_packet(s_, Rc, tc, us, vs, rh, dirs);
                for (int i = 0; i < 16; ++i) counts[band] += valid[i] ? 1 : 0;
                rtcIntersect16(valid, top_->scene(), &ctx, &rh);
                for (int l = 0; l < p_.num_lights; ++l) {
                    RTCRay16 sr;
                    alignas(64) int sv[16];
                    for (int i = 0; i < 16; ++i) {
                        sv[i] = 0;
                        if (!valid[i] || rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) continue;
                        const Vec3 x = tc + double(rh.ray.tfar[i]) * dirs[i];
                        Vec3 ng = mul(p_.mesh_R(int(rh.hit.instID[0][i])),
                                      Vec3{rh.hit.Ng_x[i], rh.hit.Ng_y[i], rh.hit.Ng_z[i]});
                        if (dot(ng, dirs[i]) > 0) ng = -ng;
                        if (!(dot(ng, p_.light_p(l) - x) > 0)) continue;
                        const Vec3 o = shadow_origin(s_, int(rh.hit.instID[0][i]), x, (1.0 / length(ng)) * ng);
                        set_shadow_lane(sr, i, o, p_.light_p(l) - o);
                        sv[i] = -1;
                        counts[band] += 1;
                    }
                    RTCIntersectContext sctx;
                    rtcInitIntersectContext(&sctx);
                    rtcOccluded16(sv, top_->scene(), &sctx, &sr);
                }
            });
        },
        poll);
    int64_t total = 0;
    for (int64_t c : counts) total += c;
    return total;
}

namespace {
// shade(): records in chunks of kRecordChunk (in band order); samples moved
// away from their traced pose may land anywhere, so each chunk's strip spans
// the rows its moved samples reach (a first pass finds them).
template <class Splat>
std::vector<double> shade_splat(const std::vector<HitRecord>& recs, const Settings& s, const ParamSet& p,
                                const double base[3], const Poll& poll, Splat&& splat) {
    const int n = static_cast<int>((recs.size() + kRecordChunk - 1) / kRecordChunk);
    std::vector<std::pair<int, int>> rows(n, {0, 0});
    const int reach = static_cast<int>(std::ceil(s.filter.radius)) + 1;
    parallel_for(
        n, s.threads,
        [&](int chunk) {
            const size_t lo = static_cast<size_t>(chunk) * kRecordChunk, hi = std::min(recs.size(), lo + kRecordChunk);
            double vmin = INFINITY, vmax = -INFINITY;
            for (size_t i = lo; i < hi; ++i) {
                const SampleEval e = evaluate_sample(recs[i], s, p, false);
                if (!e.valid || !(std::fabs(e.proj.v) < 1e9)) continue;
                vmin = std::min(vmin, e.proj.v);
                vmax = std::max(vmax, e.proj.v);
            }
            if (vmin <= vmax)
                rows[chunk] = {static_cast<int>(std::max(-1.0, std::min<double>(s.intr.height, std::floor(vmin)))) - reach,
                               static_cast<int>(std::max(-1.0, std::min<double>(s.intr.height, std::floor(vmax)))) + reach};
        },
        poll);
    // strips must be sorted by first row for the reduction: order the chunks so, keep their own order on ties
    std::vector<int> order(n);
    std::iota(order.begin(), order.end(), 0);
    std::stable_sort(order.begin(), order.end(), [&](int a, int b) { return rows[a].first < rows[b].first; });
    std::vector<std::pair<int, int>> sorted(n);
    for (int k = 0; k < n; ++k) sorted[k] = rows[order[k]];
    std::vector<double> img(static_cast<size_t>(s.intr.width) * s.intr.height * 3);
    const double w = 1.0 / s.spp;
    splat_strips(
        s, sorted, base,
        [&](int k, const ImageView& strip) {
            const size_t lo = static_cast<size_t>(order[k]) * kRecordChunk, hi = std::min(recs.size(), lo + kRecordChunk);
            for (size_t i = lo; i < hi; ++i) splat(recs[i], w, strip);
        },
        poll, ImageOut{img.data(), nullptr});
    return img;
}
}  // namespace

std::vector<double> shade_image(const std::vector<HitRecord>& recs, const Settings& s, const ParamSet& p,
                                const Poll& poll) {
    return shade_splat(recs, s, p, s.background, poll, [&](const HitRecord& r, double w, const ImageView& strip) {
        splat_primal(evaluate_sample(r, s, p, false), s, w, strip);
    });
}

std::vector<double> shade_tangent(const std::vector<HitRecord>& recs, const Settings& s, const ParamSet& p,
                                  const ParamSet& d, const Poll& poll) {
    const double zero[3] = {0, 0, 0};
    return shade_splat(recs, s, p, zero, poll, [&](const HitRecord& r, double w, const ImageView& strip) {
        splat_tangent(evaluate_sample(r, s, p, false), r, s, p, d, w, strip);
    });
}

ParamSet shade_gradient(const std::vector<HitRecord>& recs, const Settings& s, const ParamSet& p,
                        const double* grad_image, const Poll& poll) {
    const int n = static_cast<int>((recs.size() + kRecordChunk - 1) / kRecordChunk);
    std::vector<ParamSet> partial(n, zeros_like(p));
    const double w = 1.0 / s.spp;
    parallel_for(
        n, s.threads,
        [&](int chunk) {
            const size_t lo = static_cast<size_t>(chunk) * kRecordChunk;
            const size_t hi = std::min(recs.size(), lo + kRecordChunk);
            ParamSet acc = zeros_like(p);  // task-local, as in Integrator::gradient
            for (size_t i = lo; i < hi; ++i)
                accumulate_gradient(evaluate_sample(recs[i], s, p, false), recs[i], s, p, w, grad_image, acc);
            partial[chunk] = std::move(acc);
        },
        poll);
    ParamSet total = zeros_like(p);
    for (const ParamSet& g : partial) total.accumulate(g);
    return total;
}

}  // namespace tigd
