// The boundary terms of METHOD.md section 4: what the interior term misses
// where a moving silhouette hides a surface, where two meshes pass through
// each other, or where a moving shadow edge falls on a surface. All are
// integrals along image curves, estimated by sampling points on mesh edges
// (or on the meshes' intersection curves); they enter the backward and the
// jvp only (the image itself is unchanged).
//
// Occlusion (front surface F hides B behind its silhouette, nu = outward
// image normal of F's silhouette, v = image velocity):
//     dI_j += -int W_j (L_B - b) ((v_F - v_B) . nu) ds
// Intersection curve of A and B (nu_A: outward normal of A's visible region,
// v_G: image velocity of the curve itself):
//     dI_j += int W_j [(L_A - b) (v_G - v_A) - (L_B - b) (v_G - v_B)] . nu_A ds
// Shadow of light l (occluder edge point e, receiver point y on the lit
// side; y moves with the shadow ray through e, y_R with the receiver):
//     dI_j += int W_j dL_l ((v_shadow - v_R) . nu_lit) ds,  dL_l = rho I_l g_l(y)
// L and b are every channel the render makes (rgb, mask, depth, normal, uv);
// shadows change rgb only.
#pragma once
#include <memory>
#include <vector>

#include "depth_guide.h"
#include "embree_scene.h"
#include "params.h"
#include "parallel.h"
#include "sample_eval.h"

namespace tigd {

struct PrimaryEdgeSample {
    double u = 0, v = 0;      // image point on the silhouette
    double nu[2] = {0, 0};    // outward image normal of the front silhouette
    double weight = 0;        // image arc length per sample
    HitRecord front, back;    // the edge point (on F) and the surface just behind it
};

struct IntersectionSample {
    double u = 0, v = 0;    // image point on the intersection curve
    double nu[2] = {0, 0};  // image normal pointing out of A's visible region, into B's
    double weight = 0;      // image arc length per sample
    HitRecord side[2];      // the points of A and of B next to the curve, on their visible sides
};

struct ShadowEdgeSample {
    int light = 0, occluder = 0;  // a point or directional light
    Vec3 e_rest;       // occluder edge point (rest frame)
    Vec3 edge_rest;    // edge direction b - a (rest frame)
    Vec3 inward_rest;  // from e toward the occluder's side of the edge (rest frame)
    HitRecord receiver;  // lit side of the shadow edge, normal facing the camera
    double weight = 0;   // 1 / (pdf * count), per unit of the edge parameter
};

struct EdgeCounts {
    int64_t primary_edges = 0, primary_samples = 0, primary_kept = 0;
    int64_t intersection_segments = 0, intersection_samples = 0, intersection_kept = 0;
    int64_t shadow_edges = 0, shadow_samples = 0, shadow_kept = 0;
};

struct EdgePlan;

// The terms the settings ask for (primary_edges, intersection_pairs,
// shadow_edges) in one view of one batch element (the context). Construction
// finds the contour edges and intersection segments and how many samples each
// term gets; the samples are traced in batches by each use and dropped, so
// memory does not grow with edge_spp. All arguments must outlive this.
class BoundaryTerms {
  public:
    // `guide`: what the view's camera samples hit (the primary term's plan uses it), or null
    BoundaryTerms(const TopLevel& top, const SampleContext& context, const Poll& poll,
                  const DepthGuide* guide = nullptr);
    ~BoundaryTerms();
    // out += d/dparams of sum_j,c grad_image[j,c] * (boundary part of dI_j,c)
    void add_gradient(const double* grad_image, ParamSet& out) const;
    // image (H*W*channels) += boundary part of dI along the tangent d
    void add_tangent(const ParamSet& d, double* image) const;
    EdgeCounts counts() const;  // traces the samples to count those kept

  private:
    void plan_primary();
    void plan_intersections();
    void plan_shadows();
    void guide_primary();  // tries at the midpoint and near the ends set each camera contour edge's share; stratifies
    void guide_shadows();  // pilots per light contour edge (midpoint, then ends) set its share of the shadow samples
    bool make_primary(int64_t k, PrimaryEdgeSample& out) const;  // false: sample k contributes nothing
    // the primary sample at `local` in [0, 1) of candidate edge `cand`'s framed range
    bool primary_at(size_t cand, double local, PrimaryEdgeSample& out) const;
    bool make_intersection(int64_t k, IntersectionSample& out) const;
    bool make_shadow(int light, int64_t k, ShadowEdgeSample& out) const;
    // the shadow sample at lam along candidate edge `cand` (out.weight is left to the caller)
    bool shadow_sample(int light, size_t cand, double lam, ShadowEdgeSample& out) const;
    template <class Consume>
    void for_each_primary(Consume&& consume) const;
    template <class Consume>
    void for_each_intersection(Consume&& consume) const;
    template <class Consume>
    void for_each_shadow(Consume&& consume) const;
    const TopLevel& top_;
    const SampleContext& c_;
    const Settings& s_;
    const ParamSet& p_;
    const Poll& poll_;
    const DepthGuide* guide_;
    std::unique_ptr<EdgePlan> primary_, intersection_;
    std::vector<std::unique_ptr<EdgePlan>> shadow_;  // one per light
    std::vector<Vec3> shadow_light_;  // per light and shadowing mesh, the light its shadow edges are found with (plan_shadows)
};

}  // namespace tigd
