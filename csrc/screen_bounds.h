// Where in an image a camera sample can hit anything: the pixels that the
// projections of the scene's face-cluster boxes (face_clusters.h) cover, so
// that the packets wholly outside them are not traced. Most of a framed
// object's image is background; those rays cost Embree a traversal and us a
// packet each, and they can only miss.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "camera.h"
#include "face_clusters.h"
#include "linalg.h"
#include "params.h"

namespace tigd {

// The world box around rest box b of mesh m placed by its pose (its 8 corners').
inline Box placed_box(const Box& b, const Settings& s, const ParamSet& p, int m) {
    Box out{{INFINITY, INFINITY, INFINITY}, {-INFINITY, -INFINITY, -INFINITY}};
    for (int c = 0; c < 8; ++c) {
        const Vec3 w = world_point(s, p, m, {c & 1 ? b.hi.x : b.lo.x, c & 2 ? b.hi.y : b.lo.y, c & 4 ? b.hi.z : b.lo.z});
        for (int a = 0; a < 3; ++a) {
            out.lo[a] = std::min(out.lo[a], w[a]);
            out.hi[a] = std::max(out.hi[a], w[a]);
        }
    }
    return out;
}

class ScreenReach {
  public:
    // The samples of a view of width x height pixels and `band` pixels of margin around it.
    ScreenReach(const Intrinsics& k, const Mat3& Rc, const Vec3& tc, int band)
        : k_(k), Rc_(Rc), tc_(tc), x0_(-band), y0_(-band), nx_(k.width + 2 * band + 1), ny_(k.height + 2 * band + 1),
          cell_(static_cast<size_t>(nx_) * ny_, 0) {}

    // Marks where the world box b can be seen. The box is widened by far more than Embree's
    // float32 rounding of rays, instances and vertices (1e-5 of its coordinates' size), and its
    // projection by 2 pixels; a box reaching behind the camera, whose projection is
    // unbounded, makes every sample count.
    void add(Box b) {
        if (everywhere_ || !(b.lo.x <= b.hi.x && b.lo.y <= b.hi.y && b.lo.z <= b.hi.z)) return;
        double size = 0;
        for (int a = 0; a < 3; ++a) size = std::max({size, std::fabs(b.lo[a]), std::fabs(b.hi[a]), std::fabs(tc_[a])});
        const Vec3 pad{1e-5 * size, 1e-5 * size, 1e-5 * size};
        b.lo = b.lo - pad;
        b.hi = b.hi + pad;
        double u0 = INFINITY, v0 = INFINITY, u1 = -INFINITY, v1 = -INFINITY;
        for (int c = 0; c < 8; ++c) {
            const Vec3 w{c & 1 ? b.hi.x : b.lo.x, c & 2 ? b.hi.y : b.lo.y, c & 4 ? b.hi.z : b.lo.z};
            const Vec3 x = mul_t(Rc_, w - tc_);
            if (!(x.z > 0)) {
                everywhere_ = true;
                return;
            }
            const double u = k_.fx * x.x / x.z + k_.cx, v = k_.fy * x.y / x.z + k_.cy;
            u0 = std::min(u0, u); u1 = std::max(u1, u);
            v0 = std::min(v0, v); v1 = std::max(v1, v);
        }
        if (!(std::isfinite(u0) && std::isfinite(u1) && std::isfinite(v0) && std::isfinite(v1))) {
            everywhere_ = true;
            return;
        }
        if (u1 + 2 < x0_ || u0 - 2 >= x0_ + nx_ || v1 + 2 < y0_ || v0 - 2 >= y0_ + ny_) return;  // beside the view
        // the cells of the pixels [floor(u0 - 2), floor(u1 + 2)] x [...], clamped to the samples' range
        const int c0 = clamp_x(u0 - 2), c1 = clamp_x(u1 + 2), r0 = clamp_y(v0 - 2), r1 = clamp_y(v1 + 2);
        for (int r = r0; r <= r1; ++r) std::fill(&cell_[static_cast<size_t>(r) * nx_ + c0],
                                                 &cell_[static_cast<size_t>(r) * nx_ + c1] + 1, 1);
    }
    // Whether a sample at image position (u, v) can hit anything.
    bool contains(double u, double v) const {
        if (everywhere_) return true;
        const int c = static_cast<int>(std::floor(u)) - x0_, r = static_cast<int>(std::floor(v)) - y0_;
        if (c < 0 || c >= nx_ || r < 0 || r >= ny_) return true;  // not a sample of this view: not judged
        return cell_[static_cast<size_t>(r) * nx_ + c] != 0;
    }
    // Whether any sample of pixels [px0, px1] x [py0, py1] (offsets in [0, 1]) can hit anything.
    bool may_reach(int px0, int py0, int px1, int py1) const {
        if (everywhere_) return true;
        const int c0 = std::max(0, px0 - x0_), c1 = std::min(nx_ - 1, px1 + 1 - x0_);
        const int r0 = std::max(0, py0 - y0_), r1 = std::min(ny_ - 1, py1 + 1 - y0_);
        for (int r = r0; r <= r1; ++r)
            for (int c = c0; c <= c1; ++c)
                if (cell_[static_cast<size_t>(r) * nx_ + c]) return true;
        return false;
    }

  private:
    int clamp_x(double u) const { return static_cast<int>(std::clamp(std::floor(u) - x0_, 0.0, nx_ - 1.0)); }
    int clamp_y(double v) const { return static_cast<int>(std::clamp(std::floor(v) - y0_, 0.0, ny_ - 1.0)); }

    Intrinsics k_;
    Mat3 Rc_;
    Vec3 tc_;
    int x0_, y0_, nx_, ny_;
    std::vector<uint8_t> cell_;  // per pixel of the samples' range (margin included): 1 where a box reaches
    bool everywhere_ = false;
};

}  // namespace tigd
