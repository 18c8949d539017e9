// The sample loop: generates the camera samples of every pixel (and of the
// band outside the image the filter reaches), traces them with Embree in
// packets of 16, and hands each hit to one of the three modes of
// sample_eval.h. The backward re-traces the same samples (same seed, same
// keys) instead of storing them, so memory does not grow with spp.
#pragma once
#include <memory>
#include <vector>

#include "boundary_terms.h"
#include "embree_scene.h"
#include "params.h"
#include "parallel.h"
#include "sample_cache.h"
#include "sample_eval.h"

namespace tigd {

// Where an image goes: float64 or float32, H*W*3, written whole.
struct ImageOut {
    double* f64 = nullptr;
    float* f32 = nullptr;
};

// Per-hit state of one packet between the primary and the shadow rays.
struct PacketScratch {
    HitRecord rec[16];
    Vec3 xw[16], nw[16];
    int hit[16];
};

class Integrator {
  public:
    Integrator(const std::vector<std::shared_ptr<MeshBVH>>& meshes, const Settings& settings, const ParamSet& params);

    int num_bands() const;
    // The H*W*3 image into `out`; with `keep`, the hits are also offered to it for a later backward.
    void image(const Poll& poll, SampleCache* keep, ImageOut out) const;
    // With `cache`, bands it holds are not traced again.
    std::vector<double> tangent(const ParamSet& direction, const Poll& poll, const SampleCache* cache = nullptr) const;
    ParamSet gradient(const double* grad_image, const Poll& poll, const SampleCache* cache = nullptr) const;
    std::vector<HitRecord> records(const Poll& poll) const;
    // How many boundary edges and samples the backward would use (explain()).
    EdgeCounts edge_counts(const Poll& poll) const;
    // Bare Embree cost: the same primary and shadow rays, no shading or splatting.
    int64_t rays_only(const Poll& poll) const;

  private:
    // kStoreDensity: also compute each hit's log J_A0 (only stored records need it)
    template <bool kStoreDensity, class Consume>
    void trace_band(int band, Consume&& consume) const;
    template <class PacketFn>
    void for_each_packet(int band, PacketFn&& fn) const;  // fn(valid, us, vs) per packet of 16 samples
    template <bool kStoreDensity, class Consume>
    void trace_packet(const int* valid, const double* us, const double* vs, PacketScratch& scratch,
                      Consume&& consume) const;
    // Calls consume(hit) for the hits of a band: from the cache when it holds them.
    template <class Consume>
    void band_hits(int band, const SampleCache* cache, Consume&& consume) const;
    // Runs f(band, strip) over all bands in parallel, then writes base + the
    // strips (added in band order) to `out`.
    void splat_bands(const double base[3], const std::function<void(int, const ImageView&)>& f, const Poll& poll,
                     ImageOut out) const;

    Settings s_;
    ParamSet p_;
    std::unique_ptr<TopLevel> top_;
    int band_px_;  // pixels of margin outside the image
};

// shade(): the same three modes over stored records (see HitRecord).
std::vector<double> shade_image(const std::vector<HitRecord>& recs, const Settings& s, const ParamSet& p,
                                const Poll& poll);
std::vector<double> shade_tangent(const std::vector<HitRecord>& recs, const Settings& s, const ParamSet& p,
                                  const ParamSet& direction, const Poll& poll);
ParamSet shade_gradient(const std::vector<HitRecord>& recs, const Settings& s, const ParamSet& p,
                        const double* grad_image, const Poll& poll);

}  // namespace tigd
