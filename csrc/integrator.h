// The sample loop: generates the camera samples of every pixel (and of the
// band outside the image the filter reaches) of every view of every batch
// element, traces them with Embree in packets of 16, and hands each hit to
// one of the three modes of sample_eval.h. All (element, view, band) tasks of
// a call run in one parallel loop, so many small images use every core. The
// backward re-traces the samples (same seed, same keys) that the forward
// could not keep, so memory does not grow with spp.
#pragma once
#include <functional>
#include <memory>
#include <vector>

#include "appearance.h"
#include "boundary_terms.h"
#include "embree_scene.h"
#include "params.h"
#include "parallel.h"
#include "sample_cache.h"
#include "sample_eval.h"
#include "screen_bounds.h"

namespace tigd {

// Where images go: float64 or float32, written whole; ids (mesh, face) as int32 when asked.
struct ImageOut {
    double* f64 = nullptr;
    float* f32 = nullptr;
    int32_t* ids = nullptr;
};

// Dense gradients of the texture and vertex-colour arrays (target = 2 * mesh + kind), filled when wanted.
struct AppearanceGrad {
    std::vector<std::vector<double>> target;  // empty where not wanted
};

// Per-hit state of one packet between the primary and the shadow rays, and the
// primary packet itself (its constant fields set once a task).
struct PacketScratch {
    RTCRayHit16 rh;
    HitRecord rec[16];
    Traced traced[16];
    Vec3 start[16];  // smooth meshes: where shadow rays start
    int lanes[16];   // the lanes that hit
};

class Integrator {
  public:
    Integrator(const MeshList& meshes, const Settings& settings, const std::vector<ParamSet>& params,
               const Appearance& look);

    int num_bands() const;
    int num_tasks() const;  // batch elements x views x bands
    // Bytes that all the hits of a render can fill in a SampleCache (whole blocks per task).
    size_t max_hit_bytes() const;
    size_t image_values() const;  // per batch element and view: H * W * channels
    // The B*V images into `out`; with `keep`, the hits are also offered to it for a later backward.
    void image(const Poll& poll, SampleCache* keep, ImageOut out) const;
    // K tangents (d[k * B + b]: tangent k of element b; dl[k]: its appearance tangents or null):
    // K*B*V images. With `cache`, bands it holds are not traced again.
    std::vector<double> tangent(const std::vector<ParamSet>& d, const std::vector<const LookTangent*>& dl, int K,
                                const Poll& poll, const SampleCache* cache = nullptr) const;
    // Gradients of sum(grad_image * image) per batch element; appearance gradients into `agrad` when given.
    std::vector<ParamSet> gradient(const double* grad_image, const Poll& poll, const SampleCache* cache,
                                   AppearanceGrad* agrad) const;
    // Hits of element 0, per view, in band order (with each band's first record in `band_start`).
    std::vector<std::vector<HitRecord>> records(const Poll& poll, std::vector<std::vector<size_t>>& band_start) const;
    // How many boundary edges and samples the backward would use, per element and view (explain()).
    std::vector<EdgeCounts> edge_counts(const Poll& poll) const;
    // Bare Embree cost: the same primary and shadow rays, no shading or splatting.
    int64_t rays_only(const Poll& poll) const;

  private:
    struct Task {
        int b, v, band;
    };
    Task task(int k) const;
    SampleContext context(int b, int v) const { return SampleContext(s_, p_[b], look_, meshes_, v); }
    // consume(hit, u, v, traced) per hit, miss(lane, u, v) per traced sample that hit nothing
    // (samples out of the scene's reach are not traced). kStoreDensity: also compute each
    // hit's log J_A0 (only stored records need it)
    template <bool kStoreDensity, class Consume, class Miss>
    void trace_band(const Task& t, Consume&& consume, Miss&& miss) const;
    // fn(valid, us, vs) per packet of 16 samples of task t that can hit anything (see reach_)
    template <class PacketFn>
    void for_each_packet(const Task& t, PacketFn&& fn) const;
    template <bool kStoreDensity, class Consume, class Miss>
    void trace_packet(const Task& t, const int* valid, const double* us, const double* vs, PacketScratch& scratch,
                      Consume&& consume, Miss&& miss) const;
    // Calls consume(hit) for the hits of a task: from the cache when it holds them.
    template <class Consume>
    void task_hits(int k, const SampleCache* cache, Consume&& consume) const;
    // Runs f(task, strip) over all tasks in parallel (strips of `stride` values a
    // pixel), then writes base[b] + the strips of each image (in band order) to out.
    void splat_tasks(int stride, const std::function<void(int, const double*, double*)>& base,
                     const std::function<void(int, const ImageView&)>& f, const Poll& poll, double* out64,
                     float* out32) const;
    using Guides = std::vector<std::unique_ptr<DepthGuide>>;
    // One DepthGuide per element and view when the primary term is on (else none), to be
    // filled by a pass over all the hits: task_hits with `guides` notes them on the way.
    Guides depth_guides() const;
    template <class Consume>
    void task_hits(int k, const SampleCache* cache, const Guides& guides, Consume&& consume) const;
    // f(b, v, terms) per element and view; `guides`: from depth_guides, filled
    void run_boundary(const std::function<void(int, int, const BoundaryTerms&)>& f, const Guides& guides,
                      const Poll& poll) const;

    const MeshList& meshes_;
    Settings s_;
    std::vector<ParamSet> p_;
    const Appearance& look_;
    std::vector<std::unique_ptr<TopLevel>> tops_;  // one per batch element
    std::vector<ScreenReach> reach_;  // per element and view: where camera samples can hit anything
    int band_px_;  // pixels of margin outside the image
    int band_rows_;  // rows of samples per task (integrator.cpp: band_rows)
};

// shade(): the same three modes over stored records (element 0, one list per view).
std::vector<double> shade_image(const MeshList& meshes, const std::vector<std::vector<HitRecord>>& recs,
                                const Settings& s, const ParamSet& p, const Appearance& look, const Poll& poll);
std::vector<double> shade_tangent(const MeshList& meshes, const std::vector<std::vector<HitRecord>>& recs,
                                  const Settings& s, const ParamSet& p, const Appearance& look,
                                  const std::vector<ParamSet>& d, const std::vector<const LookTangent*>& dl, int K,
                                  const Poll& poll);
ParamSet shade_gradient(const MeshList& meshes, const std::vector<std::vector<HitRecord>>& recs, const Settings& s,
                        const ParamSet& p, const Appearance& look, const double* grad_image, const Poll& poll,
                        AppearanceGrad* agrad);

}  // namespace tigd
