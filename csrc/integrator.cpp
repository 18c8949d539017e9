#include "integrator.h"

#include <cmath>
#include <limits>
#include <numeric>
#include <optional>

#include "boundary_terms.h"
#include "hit_record.h"
#include "ray_packet.h"
#include "sample_eval.h"
#include "sampler.h"

namespace tigd {

namespace {
constexpr int kBandRows = 8;   // rows of samples per task (at most: see band_rows)
// Bands an image is cut into at least, where its rows allow. A small image's bands differ widely
// in cost (the object fills the middle ones): 64^2 in 9 bands kept one of 2 threads idle for a
// fifth of the forward. A constant per image, not per call or thread count: the sums' order then
// depends on neither, and a batch element or view is its single render, bit for bit.
constexpr int64_t kMinBands = 32;
constexpr int kPacket = 4;     // 4x4 pixels per packet of 16 rays
// Samples a task holds at most, unless one row alone holds more: at thousands of spp a band of
// kBandRows rows took a good part of a second, and Ctrl-C is honoured between tasks.
constexpr int64_t kTaskSamples = int64_t{1} << 20;
constexpr int kRecordChunk = 4096;
constexpr int kTangentsPerPass = 16;  // sample_eval.h: splat_tangent's kMaxK
constexpr size_t kPrefetchAhead = 8;  // kept hits between a texel prefetch and its use
constexpr int kAssembleRows = 32;     // image rows a task of the final assembly sums
// A DepthGuide notes about this many of a pixel's hits (every spp / kGuideHits-th: a pixel's hits are neighbours)
constexpr int kGuideHits = 4;
// Views of at most this many pixels get a DepthGuide. Noting the hits costs in proportion to the
// pixels; what it saves, and its effect on the noise, was measured a gain at 64^2 and none at 128^2
// and 256^2 (benchmarks/results_primary_guide.md), where the plan's fixed work weighs less anyway.
constexpr int64_t kGuideMaxPixels = 96 * 96;

// Rows of samples per task: kBandRows, fewer where that would exceed kTaskSamples or cut the
// image into fewer than kMinBands bands (whole packets: below 16 spp a packet spans kPacket rows).
int band_rows(const Settings& s, int band_px) {
    const int64_t per_row = std::max<int64_t>(1, static_cast<int64_t>(s.width + 2 * band_px) * s.spp);
    const int64_t step = s.spp >= 16 ? 1 : kPacket;
    const int64_t fit = kTaskSamples / per_row;
    const int64_t spread = static_cast<int64_t>(s.height + 2 * band_px) / kMinBands;
    const int64_t rows = std::min<int64_t>({kBandRows, fit, spread}) / step * step;
    return static_cast<int>(std::max(step, rows));
}

// The fields of a packet of primary rays that are the same for every packet of
// a task (Embree writes only tfar and the hit): set once, not per packet.
void prime_primary_packet(const SampleContext& c, RTCRayHit16& rh) {
    const float ox = static_cast<float>(c.tc.x), oy = static_cast<float>(c.tc.y), oz = static_cast<float>(c.tc.z);
    for (int i = 0; i < 16; ++i) {
        rh.ray.org_x[i] = ox;
        rh.ray.org_y[i] = oy;
        rh.ray.org_z[i] = oz;
        rh.ray.tnear[i] = 0.0f;
        rh.ray.time[i] = 0.0f;
        rh.ray.mask[i] = 0xFFFFFFFFu;
        rh.ray.id[i] = i;
        rh.ray.flags[i] = 0;
    }
}

// The rest of a packet primed by prime_primary_packet: its rays from the camera centre through (us, vs).
void make_primary_packet(const SampleContext& c, const double* us, const double* vs, RTCRayHit16& rh, Vec3* dirs) {
    for (int i = 0; i < 16; ++i) dirs[i] = mul(c.Rc, camera_ray_dir(c.intr, us[i], vs[i]));
    for (int i = 0; i < 16; ++i) {
        rh.ray.dir_x[i] = static_cast<float>(dirs[i].x);
        rh.ray.dir_y[i] = static_cast<float>(dirs[i].y);
        rh.ray.dir_z[i] = static_cast<float>(dirs[i].z);
        rh.ray.tfar[i] = std::numeric_limits<float>::infinity();
        rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
        rh.hit.instID[0][i] = RTC_INVALID_GEOMETRY_ID;
    }
}

// Sparse appearance gradients into their dense buffers (task order: see InOrder).
void commit_sparse(const SparseGrad& g, AppearanceGrad& out) {
    for (const SparseGrad::Entry& e : g.entries) {
        double* dst = out.target[e.target].data() + 3 * static_cast<size_t>(e.index);
        for (int c = 0; c < 3; ++c) dst[c] += e.v[c];
    }
}

// Reverse mode over n tasks of hits in parallel, one ParamSet per task:
// setup(k) gives task k's context, its gradient image and a zero set; hits(k, f)
// calls f on each of its hits, each evaluated at the trace pose or not. A task
// sums into its own set (neighbouring entries of one shared array would share
// cache lines, and two threads writing them would thrash) and commits its
// sparse appearance gradients in task order: the same sums on any thread count.
struct GradientTask {
    SampleContext c;
    const double* grad_image;
    ParamSet zeros;
};
template <class Setup, class Hits>
std::vector<ParamSet> gradient_tasks(int n, int threads, bool at_trace_pose, const Poll& poll, AppearanceGrad* agrad,
                                     Setup&& setup, Hits&& hits) {
    std::vector<ParamSet> partial(n);
    InOrder order;
    parallel_for(
        n, threads,
        [&](int k) {
            const GradientTask t = setup(k);
            const Settings& s = t.c.s;
            const double w = 1.0 / s.spp;
            ParamSet acc = t.zeros;
            SparseGrad sparse;
            try {
                GradientRun run(t.c, at_trace_pose, w, t.grad_image, acc, agrad ? &sparse : nullptr);
                hits(k, [&](const HitRecord& r) {
                    if (s.wants_grad(r.mesh)) run.add(r);  // a static mesh: its samples add nothing
                });
                run.finish();
                if (agrad) order.run(k, [&] { commit_sparse(sparse, *agrad); });
            } catch (...) {
                order.abort();
                throw;
            }
            partial[k] = std::move(acc);
        },
        poll);
    return partial;
}

// Each task splats into a private strip of rows [rows[k].first, rows[k].second)
// of image image_of[k]; every pixel is then base + the strips of its image that
// cover it, added in task order: no locks, no barrier between tasks, and the
// same sum on any thread count. Within an image, strips must be sorted by first row.
void splat_strips(const Settings& s, int images, int stride, const std::vector<int>& image_of,
                  const std::vector<std::pair<int, int>>& rows, const std::function<void(int, const double*, double*)>& base,
                  const std::function<void(int, const ImageView&)>& f, const Poll& poll, double* out64, float* out32) {
    const int n = static_cast<int>(rows.size()), W = s.width, H = s.height;
    std::vector<ImageView> strips(n);
    std::vector<std::vector<double>> storage(n);
    for (int k = 0; k < n; ++k) {
        const int row0 = std::max(0, rows[k].first), row1 = std::min(H, rows[k].second);
        strips[k] = ImageView{nullptr, W, row0, std::max(row0, row1), stride};
    }
    parallel_for(
        n, s.threads,
        [&](int k) {
            storage[k].assign(static_cast<size_t>(strips[k].row1 - strips[k].row0) * W * stride, 0.0);
            strips[k].data = storage[k].data();
            f(k, strips[k]);
        },
        poll);
    std::vector<std::vector<int>> of_image(images);
    for (int k = 0; k < n; ++k) of_image[image_of[k]].push_back(k);
    const size_t row_len = static_cast<size_t>(W) * stride, image_len = row_len * H;
    // in blocks of rows, so that one image is assembled on every thread too (each pixel's sum
    // is the same whichever block holds it)
    const int blocks = (H + kAssembleRows - 1) / kAssembleRows;
    parallel_for(
        images * blocks, s.threads,
        [&](int task) {
            const int img = task / blocks, row0 = task % blocks * kAssembleRows;
            const int row1 = std::min(H, row0 + kAssembleRows);
            const std::vector<int>& ks = of_image[img];
            std::vector<double> acc(row_len), px(stride);
            base(img, nullptr, px.data());
            for (int row = row0, first = 0; row < row1; ++row) {
                while (first < static_cast<int>(ks.size()) && strips[ks[first]].row1 <= row) ++first;  // finished
                for (size_t i = 0; i < row_len; ++i) acc[i] = px[i % stride];
                for (int q = first; q < static_cast<int>(ks.size()) && strips[ks[q]].row0 <= row; ++q) {
                    const ImageView& st = strips[ks[q]];
                    if (row >= st.row1) continue;
                    const double* src = st.pixel(row, 0);
                    for (size_t i = 0; i < row_len; ++i) acc[i] += src[i];
                }
                const size_t at = img * image_len + row * row_len;
                if (out64) std::copy(acc.begin(), acc.end(), out64 + at);
                if (out32)
                    for (size_t i = 0; i < row_len; ++i) out32[at + i] = static_cast<float>(acc[i]);
            }
        },
        poll);
}
}  // namespace

Integrator::Integrator(const MeshList& meshes, const Settings& settings, const std::vector<ParamSet>& params,
                       const Appearance& look)
    : meshes_(meshes), s_(settings), p_(params), look_(look), band_px_(settings.filter.band()),
      band_rows_(band_rows(settings, band_px_)) {
    for (const ParamSet& p : p_) tops_.emplace_back(new TopLevel(meshes, p, settings.pivots));
    for (size_t b = 0; b < p_.size(); ++b) {
        const ParamSet& p = p_[b];
        std::vector<Box> world;  // the meshes' cluster boxes placed by this element's poses
        for (size_t m = 0; m < meshes.size(); ++m)
            for (const Box& r : meshes[m]->clusters()) world.push_back(placed_box(r, s_, p, static_cast<int>(m)));
        for (int v = 0; v < p.num_views; ++v) {
            const SampleContext c = context(static_cast<int>(b), v);
            reach_.emplace_back(c.intr, c.Rc, c.tc, band_px_);
            for (const Box& w : world) reach_.back().add(w);
        }
    }
}

int Integrator::num_bands() const {
    const int rows = s_.height + 2 * band_px_;
    return (rows + band_rows_ - 1) / band_rows_;
}

int Integrator::num_tasks() const {
    return static_cast<int>(p_.size()) * (p_.empty() ? 0 : p_[0].num_views) * num_bands();
}

size_t Integrator::max_hit_bytes() const {
    const size_t per_task = static_cast<size_t>(band_rows_) * (s_.width + 2 * band_px_) * s_.spp;
    return static_cast<size_t>(num_tasks()) * ((per_task + kHitBlock - 1) / kHitBlock) * kHitBlock * sizeof(KeptHit);
}

size_t Integrator::image_values() const {
    return static_cast<size_t>(s_.width) * s_.height * s_.channels.count;
}

Integrator::Task Integrator::task(int k) const {
    const int nb = num_bands(), V = p_[0].num_views;
    return Task{k / (nb * V), (k / nb) % V, k % nb};
}

void Integrator::splat_tasks(int stride, const std::function<void(int, const double*, double*)>& base,
                             const std::function<void(int, const ImageView&)>& f, const Poll& poll, double* out64,
                             float* out32) const {
    // a band's samples reach its rows plus the filter's reach
    const int n = num_tasks(), nb = num_bands();
    std::vector<std::pair<int, int>> rows(n);
    std::vector<int> image_of(n);
    for (int k = 0; k < n; ++k) {
        const int band = k % nb, y0 = -band_px_ + band * band_rows_;
        rows[k] = {y0 - band_px_, y0 + band_rows_ + band_px_};
        image_of[k] = k / nb;
    }
    splat_strips(s_, n / std::max(nb, 1), stride, image_of, rows, base, f, poll, out64, out32);
}

template <bool kStoreDensity, class Consume, class Miss>
void Integrator::trace_packet(const Task& t, const int* valid, const double* us, const double* vs,
                              PacketScratch& scratch, Consume&& consume, Miss&& miss) const {
    const SampleContext c = context(t.b, t.v);
    const ParamSet& p = p_[t.b];
    const TopLevel& top = *tops_[t.b];
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
    RTCRayHit16& rh = scratch.rh;
    Vec3 dirs[16];
    make_primary_packet(c, us, vs, rh, dirs);
    rtcIntersect16(valid, top.scene(), &ctx, &rh);

    // per-band scratch (see trace_band): no per-packet zeroing of these arrays
    HitRecord* rec = scratch.rec;
    Traced* tr = scratch.traced;
    // the lanes that hit, in lane order: the loops below visit only them (most lanes of a
    // packet beside a small object miss), and a packet of misses ends here
    int* lanes = scratch.lanes;
    int nh = 0;
    bool smooth = false;
    for (int i = 0; i < 16; ++i) {
        if (!valid[i]) continue;
        if (rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) {
            miss(i, us[i], vs[i]);
            continue;
        }
        const unsigned m = rh.hit.instID[0][i];
        Vec3 xwi, nwi;
        if (!make_hit_record(top, s_, p, m, rh.hit.primID[i], rh.hit.u[i], rh.hit.v[i], dirs[i], rec[i], xwi, nwi)) {
            miss(i, us[i], vs[i]);  // degenerate face: treated as a miss
            continue;
        }
        if (kStoreDensity) {  // evaluate_sample checks the projection of the others
            const Vec3 xc = mul_t(c.Rc, xwi - c.tc), nc = mul_t(c.Rc, nwi);
            const Projection pr = project(c.intr, xc, nc, s_.grazing_cos);
            if (!pr.valid) continue;
            rec[i].logJ0 = log_area_jacobian(c.intr, xc, nc, pr, s_.grazing_cos);
            if (!std::isfinite(rec[i].logJ0)) continue;
        }
        const MeshLook& look = look_.of(static_cast<int>(m));
        if (look.corner_uv) corner_lerp(look.corner_uv, 2, rec[i].face, rec[i].b1, rec[i].b2, tr[i].uv);
        if (look.textured()) {
            tr[i].taps = texel_taps(look, tr[i].uv[0], tr[i].uv[1]);
            prefetch_texels(look, tr[i].taps);
        }
        smooth |= look.smooth();
        tr[i].xw = xwi;
        tr[i].nw = nwi;
        tr[i].ns_w = nwi;
        lanes[nh++] = i;
    }
    if (nh == 0) return;

    // smooth meshes shade with their interpolated normal, and start shadow rays at the terminator point
    Vec3* start_buf = scratch.start;
    if (smooth) {
        for (int j = 0; j < nh; ++j) {
            const int i = lanes[j], m = rec[i].mesh;
            shading_frame(*meshes_[m], look_.of(m), rec[i], p.mesh_R(m), ParamSet::load_vec(&s_.pivots[3 * m]),
                          p.mesh_t(m), tr[i].xw, tr[i].nw, tr[i].ns_w, start_buf[i]);
        }
    }
    for (int l = 0; l < p.num_lights; ++l) {
        RTCRay16 sr;
        alignas(64) int svalid[16] = {};
        bool any = false;
        for (int j = 0; j < nh; ++j) {
            const int i = lanes[j];
            const ShadowRay r =
                shadow_ray(s_, p, rec[i].mesh, l, tr[i].xw, tr[i].nw, tr[i].ns_w, smooth ? start_buf[i] : tr[i].xw);
            if (r.always_lit) rec[i].visible |= uint64_t{1} << l;
            if (!r.needed) continue;  // light behind the surface: no contribution, no ray
            set_shadow_lane(sr, i, r.origin, r.dir, r.tnear, r.tfar);
            svalid[i] = -1;
            any = true;
        }
        if (!any) continue;
        RTCIntersectContext sctx;
        rtcInitIntersectContext(&sctx);
        rtcOccluded16(svalid, top.scene(), &sctx, &sr);
        for (int j = 0; j < nh; ++j) {
            const int i = lanes[j];
            if (svalid[i] && sr.tfar[i] >= 0) rec[i].visible |= (uint64_t{1} << l);
        }
    }
    for (int j = 0; j < nh; ++j) {
        const int i = lanes[j];
        consume(rec[i], us[i], vs[i], &tr[i]);
    }
}

template <bool kStoreDensity, class Consume, class Miss>
void Integrator::trace_band(const Task& t, Consume&& consume, Miss&& miss) const {
    PacketScratch scratch;
    prime_primary_packet(context(t.b, t.v), scratch.rh);
    for_each_packet(t, [&](const int* valid, const double* us, const double* vs) {
        trace_packet<kStoreDensity>(t, valid, us, vs, scratch, consume, miss);
    });
}

template <class PacketFn>
void Integrator::for_each_packet(const Task& t, PacketFn&& fn) const {
    // Only the packets with a sample where the scene can be hit are traced; the others could
    // only miss. Whole packets are skipped, so a traced packet holds the same rays, and gives
    // the same hits, as it would without this.
    const ScreenReach& reach = reach_[t.b * p_[t.b].num_views + t.v];
    auto trace = [&](const int* valid, const double* us, const double* vs) {
        bool inside = false;
        for (int i = 0; i < 16; ++i) inside |= valid[i] && reach.contains(us[i], vs[i]);
        if (inside) fn(valid, us, vs);
    };
    const int b = band_px_;
    const int x0 = -b, x1 = s_.width + b;
    const int y0 = -b + t.band * band_rows_;
    const int y1 = std::min(y0 + band_rows_, s_.height + b);
    const uint64_t ext_w = static_cast<uint64_t>(x1 - x0);
    alignas(64) int valid[16];
    double us[16], vs[16];
    auto key = [&](int px, int py) { return static_cast<uint64_t>(py + b) * ext_w + static_cast<uint64_t>(px + b); };
    if (s_.spp >= 16) {
        // a pixel's own samples together, 16 to a packet: the most coherent rays (small images
        // especially, where a 4x4 block of pixels spans a wide cone)
        // a pixel out of reach starts and ends its packets when spp is a multiple of 16: skipped whole
        const bool whole_packets = s_.spp % 16 == 0;
        int lanes = 0;
        for (int py = y0; py < y1; ++py)
            for (int px = x0; px < x1; ++px) {
                if (whole_packets && !reach.may_reach(px, py, px, py)) continue;
                const PixelShift shift = pixel_shift(s_.seed, key(px, py));
                for (int s = 0; s < s_.spp;) {
                    const int n = std::min(16 - lanes, s_.spp - s);
                    pixel_samples(shift, static_cast<uint32_t>(s), n, s_.pattern, us + lanes, vs + lanes);
                    for (int i = lanes; i < lanes + n; ++i) {
                        us[i] += px;
                        vs[i] += py;
                        valid[i] = -1;
                    }
                    s += n;
                    lanes += n;
                    if (lanes == 16) {
                        trace(valid, us, vs);
                        lanes = 0;
                    }
                }
            }
        if (lanes) {
            for (int i = lanes; i < 16; ++i) valid[i] = 0;
            trace(valid, us, vs);
        }
        return;
    }
    // fewer samples than a packet: 4x4 pixels, one sample of each, spp times
    PixelShift shifts[16];
    for (int by = y0; by < y1; by += kPacket) {
        for (int bx = x0; bx < x1; bx += kPacket) {
            if (!reach.may_reach(bx, by, bx + kPacket - 1, by + kPacket - 1)) continue;  // all its packets
            for (int i = 0; i < 16; ++i) {
                const int px = bx + i % kPacket, py = by + i / kPacket;
                valid[i] = (px < x1 && py < y1) ? -1 : 0;
                shifts[i] = pixel_shift(s_.seed, key(px, py));
            }
            for (int s = 0; s < s_.spp; ++s) {
                for (int i = 0; i < 16; ++i) {
                    double ox, oy;
                    pixel_sample(shifts[i], static_cast<uint32_t>(s), s_.pattern, ox, oy);
                    us[i] = bx + i % kPacket + ox;
                    vs[i] = by + i / kPacket + oy;
                }
                trace(valid, us, vs);
            }
        }
    }
}

template <class Consume>
void Integrator::task_hits(int k, const SampleCache* cache, Consume&& consume) const {
    if (cache && cache->has(k)) {
        if (!look_.any_textured()) return cache->band(k).for_each(meshes_, consume);
        // kept hits: start loading the texels of the hit a few records ahead (see prefetch_texels)
        cache->band(k).for_each_ahead(
            meshes_, kPrefetchAhead,
            [&](const KeptHit& h) {
                const MeshLook& look = look_.of(h.mesh());
                if (look.textured()) prefetch_texels(look, h.face, h.b1, h.b2);
            },
            consume);
    } else {
        trace_band<false>(task(k), [&](const HitRecord& r, double, double, const Traced*) { consume(r); },
                          [](int, double, double) {});
    }
}

Integrator::Guides Integrator::depth_guides() const {
    Guides out;
    if (!s_.primary_edges || !(s_.edge_spp > 0) || s_.primary_guide_floor >= 1 ||
        static_cast<int64_t>(s_.width) * s_.height > kGuideMaxPixels)
        return out;
    for (size_t i = 0; i < p_.size() * p_[0].num_views; ++i)
        out.emplace_back(new DepthGuide(s_.width, s_.height, band_px_));
    return out;
}

template <class Consume>
void Integrator::task_hits(int k, const SampleCache* cache, const Guides& guides, Consume&& consume) const {
    // One instantiation of the trace whether or not there is a guide (a branch per hit): more
    // copies of the packet loop in this file made the compiler inline less in the forward's.
    const Task t = task(k);
    DepthGuide* guide = guides.empty() ? nullptr : guides[t.b * p_[0].num_views + t.v].get();
    std::optional<DepthGuide::Placement> placed;
    if (guide) placed.emplace(context(t.b, t.v));
    const uint32_t stride = static_cast<uint32_t>(std::max(1, s_.spp / kGuideHits));
    uint32_t n = 0;
    task_hits(k, cache, [&](const HitRecord& r) {
        if (guide && n++ % stride == 0) guide->note(*placed, r);
        consume(r);
    });
}

void Integrator::image(const Poll& poll, SampleCache* keep, ImageOut out) const {
    const double w = 1.0 / s_.spp;
    const int C = s_.channels.count, W = s_.width, H = s_.height;
    // ids: the mesh and face of each pixel's sample nearest its centre (-1: a miss; a pixel out
    // of the scene's reach, whose samples are not traced, keeps the -1 all its misses would give)
    std::vector<float> nearest;
    if (out.ids) {
        nearest.assign(static_cast<size_t>(p_.size()) * p_[0].num_views * W * H, INFINITY);
        std::fill(out.ids, out.ids + nearest.size() * 2, -1);
    }
    auto note_id = [&](const Task& t, double u, double v, int32_t mesh, int32_t face) {
        const int col = static_cast<int>(std::floor(u)), row = static_cast<int>(std::floor(v));
        if (col < 0 || col >= W || row < 0 || row >= H) return;
        const double du = u - col - 0.5, dv = v - row - 0.5;
        const size_t at = (static_cast<size_t>(t.b * p_[0].num_views + t.v) * H + row) * W + col;
        const float d2 = static_cast<float>(du * du + dv * dv);
        if (d2 < nearest[at]) {  // strictly nearer: the first of equals wins (samples come in a fixed order)
            nearest[at] = d2;
            out.ids[2 * at] = mesh;
            out.ids[2 * at + 1] = face;
        }
    };
    // Misses contribute W (b - b) = 0: the constant background is a control
    // variate, so a constant background is exact in every pixel, and the
    // image is b + sum_i W (A_i - b) / spp, still linear and unbiased.
    const int nb = num_bands(), V = p_[0].num_views;
    splat_tasks(
        C,
        [&](int img, const double*, double* px) {
            const SampleContext c = context(img / V, img % V);
            for (int ch = 0; ch < C; ++ch) px[ch] = c.background(ch);
        },
        [&](int k, const ImageView& strip) {
            const Task t{k / (nb * V), (k / nb) % V, k % nb};
            const SampleContext c = context(t.b, t.v);
            HitList hits;
            PixelTiles tiles(s_.filter, C);
            bool keeping = keep != nullptr;
            trace_band<false>(
                t,
                [&](const HitRecord& r, double u, double v, const Traced* traced) {
                    if (keeping && hits.needs_block()) {
                        if (KeptHit* block = keep->take_block()) {
                            hits.add_block(block);
                        } else {  // budget spent: this band will be re-traced
                            keep->give_back(hits);
                            keeping = false;
                        }
                    }
                    if (keeping) hits.push_back(r, *meshes_[r.mesh]);
                    if (out.ids) note_id(t, u, v, r.mesh, static_cast<int32_t>(r.face));
                    splat_primal(evaluate_sample(r, c, true, false, traced), c, w, tiles, strip);
                },
                [&](int, double u, double v) {
                    if (out.ids) note_id(t, u, v, -1, -1);
                });
            tiles.flush_all(strip);
            if (keeping) keep->keep(k, std::move(hits));
        },
        poll, out.f64, out.f32);
}

std::vector<double> Integrator::tangent(const std::vector<ParamSet>& d, const std::vector<const LookTangent*>& dl,
                                        int K, const Poll& poll, const SampleCache* cache) const {
    const int B = static_cast<int>(p_.size()), V = p_[0].num_views, C = s_.channels.count, nb = num_bands();
    const size_t per_image = image_values();
    std::vector<double> out(static_cast<size_t>(K) * B * V * per_image, 0.0);
    const double w = 1.0 / s_.spp;
    const Guides guides = depth_guides(), none;
    // K tangents in passes of up to kTangentsPerPass, sharing each pass's trace and evaluation
    for (int k0 = 0; k0 < K; k0 += kTangentsPerPass) {
        const int Kp = std::min(kTangentsPerPass, K - k0);
        std::vector<double> pass(static_cast<size_t>(B) * V * per_image * Kp);
        splat_tasks(
            Kp * C,
            [&](int img, const double*, double* px) {  // the image is b + ...: its tangent starts at db
                const SampleContext c = context(img / V, img % V);
                for (int k = 0; k < Kp; ++k)
                    for (int ch = 0; ch < C; ++ch)
                        px[k * C + ch] = (ch < 3 && c.s.channels.rgb == 0) ? d[(k0 + k) * B + img / V].background[ch] : 0.0;
            },
            [&](int task_k, const ImageView& strip) {
                const Task t{task_k / (nb * V), (task_k / nb) % V, task_k % nb};
                const SampleContext c = context(t.b, t.v);
                ParamSet dk[kTangentsPerPass];
                const LookTangent* lk[kTangentsPerPass];
                for (int k = 0; k < Kp; ++k) {
                    dk[k] = d[(k0 + k) * B + t.b];
                    lk[k] = dl.empty() ? nullptr : dl[k0 + k];
                }
                // the first pass also fills the boundary terms' guides
                task_hits(task_k, cache, k0 == 0 ? guides : none, [&](const HitRecord& r) {
                    splat_tangent(evaluate_sample(r, c, true), r, c, dk, lk, Kp, w, strip);
                });
            },
            poll, pass.data(), nullptr);
        // de-interleave (B, V, H, W, Kp, C) into K images of (B, V, H, W, C)
        const size_t pixels = static_cast<size_t>(B) * V * s_.width * s_.height;
        for (int k = 0; k < Kp; ++k) {
            double* dst = out.data() + static_cast<size_t>(k0 + k) * B * V * per_image;
            for (size_t q = 0; q < pixels; ++q)
                for (int ch = 0; ch < C; ++ch) dst[q * C + ch] = pass[(q * Kp + k) * C + ch];
        }
    }
    if (s_.primary_edges || s_.shadow_edges || !s_.intersection_pairs.empty()) {
        run_boundary(
            [&](int b, int v, const BoundaryTerms& terms) {
                for (int k = 0; k < K; ++k)
                    terms.add_tangent(d[k * B + b], out.data() + (static_cast<size_t>(k) * B * V + b * V + v) * per_image);
            },
            guides, poll);
    }
    return out;
}

void Integrator::run_boundary(const std::function<void(int, int, const BoundaryTerms&)>& f, const Guides& guides,
                              const Poll& poll) const {
    const int B = static_cast<int>(p_.size()), V = p_[0].num_views;
    for (int b = 0; b < B; ++b)
        for (int v = 0; v < V; ++v) {
            const SampleContext c = context(b, v);
            f(b, v, BoundaryTerms(*tops_[b], c, poll, guides.empty() ? nullptr : guides[b * V + v].get()));
        }
}

std::vector<ParamSet> Integrator::gradient(const double* grad_image, const Poll& poll, const SampleCache* cache,
                                           AppearanceGrad* agrad) const {
    const int n = num_tasks(), B = static_cast<int>(p_.size()), V = p_[0].num_views, nb = num_bands();
    const size_t per_image = image_values();
    const Guides guides = depth_guides();
    const std::vector<ParamSet> partial = gradient_tasks(
        n, s_.threads, true, poll, agrad,
        [&](int k) {
            const Task t{k / (nb * V), (k / nb) % V, k % nb};
            return GradientTask{context(t.b, t.v), grad_image + static_cast<size_t>(t.b * V + t.v) * per_image,
                                p_[t.b].zeros()};
        },
        [&](int k, auto&& f) { task_hits(k, cache, guides, f); });
    std::vector<ParamSet> total;
    for (int b = 0; b < B; ++b) {
        ParamSet sum = p_[b].zeros();
        for (int q = b * V * nb; q < (b + 1) * V * nb; ++q) sum.accumulate(partial[q]);  // fixed order: deterministic
        // the image is b + sum W (A - b): every pixel's rgb has d/db = 1 before the samples' share
        if (s_.channels.rgb == 0)
            for (int v = 0; v < V; ++v) {
                const double* g = grad_image + static_cast<size_t>(b * V + v) * per_image;
                for (size_t q = 0; q < per_image; q += s_.channels.count)
                    for (int ch = 0; ch < 3; ++ch) sum.background[ch] += g[q + ch];
            }
        total.push_back(std::move(sum));
    }
    if (s_.primary_edges || s_.shadow_edges || !s_.intersection_pairs.empty()) {
        run_boundary(
            [&](int b, int v, const BoundaryTerms& terms) {
                terms.add_gradient(grad_image + static_cast<size_t>(b * V + v) * per_image, total[b]);
            },
            guides, poll);
    }
    return total;
}

std::vector<EdgeCounts> Integrator::edge_counts(const Poll& poll) const {
    const Guides guides = depth_guides();
    if (!guides.empty())  // explain() makes no other pass over the hits: this one traces them
        parallel_for(num_tasks(), s_.threads, [&](int k) { task_hits(k, nullptr, guides, [](const HitRecord&) {}); },
                     poll);
    std::vector<EdgeCounts> out;
    run_boundary([&](int, int, const BoundaryTerms& terms) { out.push_back(terms.counts()); }, guides, poll);
    return out;
}

std::vector<std::vector<HitRecord>> Integrator::records(const Poll& poll,
                                                        std::vector<std::vector<size_t>>& band_start) const {
    const int V = p_[0].num_views, nb = num_bands(), n = V * nb;  // element 0's tasks
    std::vector<std::vector<HitRecord>> per_task(n);
    parallel_for(
        n, s_.threads,
        [&](int k) {
            trace_band<true>(task(k), [&](const HitRecord& r, double, double, const Traced*) { per_task[k].push_back(r); },
                             [](int, double, double) {});
        },
        poll);
    std::vector<std::vector<HitRecord>> out(V);
    band_start.assign(V, {});
    for (int k = 0; k < n; ++k) {
        const int v = k / nb;
        band_start[v].push_back(out[v].size());
        out[v].insert(out[v].end(), per_task[k].begin(), per_task[k].end());
    }
    return out;
}

int64_t Integrator::rays_only(const Poll& poll) const {
    // The rays of trace_packet (for_each_packet: the same packets out of reach left out), with
    // shadow rays sent from the hit (org + t dir)
    // where the face looks toward the light; nothing else.
    const int n = num_tasks();
    std::vector<int64_t> counts(n, 0);
    parallel_for(
        n, s_.threads,
        [&](int k) {
            const Task t = task(k);
            const SampleContext c = context(t.b, t.v);
            const ParamSet& p = p_[t.b];
            const TopLevel& top = *tops_[t.b];
            RTCIntersectContext ctx;
            rtcInitIntersectContext(&ctx);
            ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
            RTCRayHit16 rh;
            prime_primary_packet(c, rh);
            for_each_packet(t, [&](const int* valid, const double* us, const double* vs) {
                Vec3 dirs[16];
                make_primary_packet(c, us, vs, rh, dirs);
                for (int i = 0; i < 16; ++i) counts[k] += valid[i] ? 1 : 0;
                rtcIntersect16(valid, top.scene(), &ctx, &rh);
                for (int l = 0; l < p.num_lights; ++l) {
                    RTCRay16 sr;
                    alignas(64) int sv[16];
                    for (int i = 0; i < 16; ++i) {
                        sv[i] = 0;
                        if (!valid[i] || rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) continue;
                        const Vec3 x = c.tc + double(rh.ray.tfar[i]) * dirs[i];
                        const int m = static_cast<int>(rh.hit.instID[0][i]);
                        Vec3 ng = mul(p.mesh_R(m), Vec3{rh.hit.Ng_x[i], rh.hit.Ng_y[i], rh.hit.Ng_z[i]});
                        if (dot(ng, dirs[i]) > 0) ng = -ng;
                        ng = (1.0 / length(ng)) * ng;
                        const ShadowRay r = shadow_ray(s_, p, m, l, x, ng, ng, x);
                        if (!r.needed) continue;
                        set_shadow_lane(sr, i, r.origin, r.dir, r.tnear, r.tfar);
                        sv[i] = -1;
                        counts[k] += 1;
                    }
                    RTCIntersectContext sctx;
                    rtcInitIntersectContext(&sctx);
                    rtcOccluded16(sv, top.scene(), &sctx, &sr);
                }
            });
        },
        poll);
    int64_t total = 0;
    for (int64_t c : counts) total += c;
    return total;
}

namespace {
// shade(): records in chunks of kRecordChunk (per view, in band order);
// samples moved away from their traced pose may land anywhere, so each
// chunk's strip spans the rows its moved samples reach (a first pass finds them).
// splat(first, end, context, weight, strip) splats one chunk's records.
template <class Splat>
std::vector<double> shade_splat(const MeshList& meshes, const std::vector<std::vector<HitRecord>>& recs,
                                const Settings& s, const ParamSet& p, const Appearance& look, int stride,
                                const std::function<void(int, const double*, double*)>& base, const Poll& poll,
                                Splat&& splat) {
    struct Chunk {
        int view;
        size_t lo, hi;
    };
    std::vector<Chunk> chunks;
    for (int v = 0; v < static_cast<int>(recs.size()); ++v)
        for (size_t lo = 0; lo < recs[v].size(); lo += kRecordChunk)
            chunks.push_back({v, lo, std::min(recs[v].size(), lo + kRecordChunk)});
    const int n = static_cast<int>(chunks.size());
    std::vector<std::pair<int, int>> rows(n, {0, 0});
    const int reach = static_cast<int>(std::ceil(s.filter.radius)) + 1;
    parallel_for(
        n, s.threads,
        [&](int k) {
            const SampleContext c(s, p, look, meshes, chunks[k].view);
            double vmin = INFINITY, vmax = -INFINITY;
            for (size_t i = chunks[k].lo; i < chunks[k].hi; ++i) {
                const SampleEval e = evaluate_sample(recs[chunks[k].view][i], c, false);
                if (!e.valid || !within_images(e.proj.v)) continue;
                vmin = std::min(vmin, e.proj.v);
                vmax = std::max(vmax, e.proj.v);
            }
            if (vmin <= vmax) {
                const double top = std::max(-1.0, std::min<double>(s.height, std::floor(vmin)));
                const double bottom = std::max(-1.0, std::min<double>(s.height, std::floor(vmax)));
                rows[k] = {static_cast<int>(top) - reach, static_cast<int>(bottom) + reach};
            }
        },
        poll);
    // within an image, strips sorted by first row (ties keep the chunks' order)
    std::vector<int> order(n);
    std::iota(order.begin(), order.end(), 0);
    std::stable_sort(order.begin(), order.end(), [&](int a, int b) {
        return chunks[a].view != chunks[b].view ? chunks[a].view < chunks[b].view : rows[a].first < rows[b].first;
    });
    std::vector<std::pair<int, int>> sorted(n);
    std::vector<int> image_of(n);
    for (int k = 0; k < n; ++k) {
        sorted[k] = rows[order[k]];
        image_of[k] = chunks[order[k]].view;
    }
    const int V = static_cast<int>(recs.size());
    std::vector<double> img(static_cast<size_t>(V) * s.width * s.height * stride);
    const double w = 1.0 / s.spp;
    splat_strips(
        s, V, stride, image_of, sorted, base,
        [&](int k, const ImageView& strip) {
            const Chunk& ch = chunks[order[k]];
            const SampleContext c(s, p, look, meshes, ch.view);
            splat(recs[ch.view].data() + ch.lo, recs[ch.view].data() + ch.hi, c, w, strip);
        },
        poll, img.data(), nullptr);
    return img;
}
}  // namespace

std::vector<double> shade_image(const MeshList& meshes, const std::vector<std::vector<HitRecord>>& recs,
                                const Settings& s, const ParamSet& p, const Appearance& look, const Poll& poll) {
    const int C = s.channels.count;
    return shade_splat(
        meshes, recs, s, p, look, C,
        [&](int v, const double*, double* px) {
            const SampleContext c(s, p, look, meshes, v);
            for (int ch = 0; ch < C; ++ch) px[ch] = c.background(ch);
        },
        poll,
        [&](const HitRecord* r, const HitRecord* end, const SampleContext& c, double w, const ImageView& strip) {
            PixelTiles tiles(s.filter, C);
            for (; r != end; ++r) splat_primal(evaluate_sample(*r, c, false), c, w, tiles, strip);
            tiles.flush_all(strip);
        });
}

std::vector<double> shade_tangent(const MeshList& meshes, const std::vector<std::vector<HitRecord>>& recs,
                                  const Settings& s, const ParamSet& p, const Appearance& look,
                                  const std::vector<ParamSet>& d, const std::vector<const LookTangent*>& dl, int K,
                                  const Poll& poll) {
    const int C = s.channels.count, V = static_cast<int>(recs.size());
    const size_t per_image = static_cast<size_t>(s.width) * s.height * C;
    std::vector<double> out(static_cast<size_t>(K) * V * per_image);
    for (int k0 = 0; k0 < K; k0 += kTangentsPerPass) {
        const int Kp = std::min(kTangentsPerPass, K - k0);
        ParamSet dk[kTangentsPerPass];
        const LookTangent* lk[kTangentsPerPass];
        for (int k = 0; k < Kp; ++k) {
            dk[k] = d[k0 + k];
            lk[k] = dl.empty() ? nullptr : dl[k0 + k];
        }
        const std::vector<double> pass = shade_splat(
            meshes, recs, s, p, look, Kp * C,
            [&](int, const double*, double* px) {
                for (int k = 0; k < Kp; ++k)
                    for (int ch = 0; ch < C; ++ch) px[k * C + ch] = (ch < 3 && s.channels.rgb == 0) ? dk[k].background[ch] : 0.0;
            },
            poll,
            [&](const HitRecord* r, const HitRecord* end, const SampleContext& c, double w, const ImageView& strip) {
                for (; r != end; ++r) splat_tangent(evaluate_sample(*r, c, false), *r, c, dk, lk, Kp, w, strip);
            });
        const size_t pixels = static_cast<size_t>(V) * s.width * s.height;
        for (int k = 0; k < Kp; ++k)
            for (size_t q = 0; q < pixels; ++q)
                for (int ch = 0; ch < C; ++ch)
                    out[(k0 + k) * V * per_image + q * C + ch] = pass[(q * Kp + k) * C + ch];
    }
    return out;
}

ParamSet shade_gradient(const MeshList& meshes, const std::vector<std::vector<HitRecord>>& recs, const Settings& s,
                        const ParamSet& p, const Appearance& look, const double* grad_image, const Poll& poll,
                        AppearanceGrad* agrad) {
    struct Chunk {
        int view;
        size_t lo, hi;
    };
    std::vector<Chunk> chunks;
    for (int v = 0; v < static_cast<int>(recs.size()); ++v)
        for (size_t lo = 0; lo < recs[v].size(); lo += kRecordChunk)
            chunks.push_back({v, lo, std::min(recs[v].size(), lo + kRecordChunk)});
    const size_t per_image = static_cast<size_t>(s.width) * s.height * s.channels.count;
    const std::vector<ParamSet> partial = gradient_tasks(
        static_cast<int>(chunks.size()), s.threads, false, poll, agrad,
        [&](int k) {
            return GradientTask{SampleContext(s, p, look, meshes, chunks[k].view),
                                grad_image + chunks[k].view * per_image, p.zeros()};
        },
        [&](int k, auto&& f) {
            for (size_t i = chunks[k].lo; i < chunks[k].hi; ++i) f(recs[chunks[k].view][i]);
        });
    ParamSet total = p.zeros();
    for (const ParamSet& g : partial) total.accumulate(g);
    if (s.channels.rgb == 0)
        for (size_t q = 0; q < recs.size() * per_image; q += s.channels.count)
            for (int ch = 0; ch < 3; ++ch) total.background[ch] += grad_image[q + ch];
    return total;
}

}  // namespace tigd
