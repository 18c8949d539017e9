// What the camera samples saw, for the primary boundary term's plan: per pixel
// of one view (and of the band around it), the largest camera depth any of its
// samples hit (0 where all missed). Nearly all silhouette edges have nothing
// visible just behind them: they are hidden by nearer surfaces, or background
// lies behind them. Where no sample near an edge saw anything deeper than the
// edge, boundary_terms.cpp gives it a smaller share of the samples (weighted by
// it: still unbiased). The backward, the jvp and explain each build it in their
// own pass over the same hits, so all three draw the same boundary samples.
#pragma once
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "filter.h"
#include "sample_eval.h"

namespace tigd {

class DepthGuide {
  public:
    DepthGuide(int width, int height, int band)
        : w_(width + 2 * band), h_(height + 2 * band), band_(band),
          bits_(new std::atomic<uint32_t>[static_cast<size_t>(w_) * h_]) {
        for (size_t i = 0; i < static_cast<size_t>(w_) * h_; ++i) bits_[i].store(0, std::memory_order_relaxed);
    }

    // Each mesh's rest frame to view c's camera frame, x_c = M x + o: composed once per task.
    struct Placement {
        std::vector<Mat3> M;
        std::vector<Vec3> o;
        Intrinsics intr;
        explicit Placement(const SampleContext& c) : intr(c.intr) {
            for (int m = 0; m < c.p.num_meshes; ++m) {
                const Mat3 R = c.p.mesh_R(m);
                Mat3 A;
                for (int j = 0; j < 3; ++j) {
                    const Vec3 col = mul_t(c.Rc, Vec3{R.m[0][j], R.m[1][j], R.m[2][j]});
                    for (int i = 0; i < 3; ++i) A.m[i][j] = col[i];
                }
                const Vec3 pivot = ParamSet::load_vec(&c.s.pivots[3 * m]);
                M.push_back(A);
                o.push_back(mul_t(c.Rc, pivot + c.p.mesh_t(m) - c.tc) - mul(A, pivot));
            }
        }
    };

    // Notes hit r of a sample of this view (at the pose it was traced at). Thread-safe, and
    // the result does not depend on the order of the calls (a max).
    void note(const Placement& pl, const HitRecord& r) {
        const Vec3 xc = mul(pl.M[r.mesh], r.x_rest) + pl.o[r.mesh];
        if (!(xc.z > 0)) return;
        const double iz = 1.0 / xc.z;
        const int at = pixel(pl.intr.fx * xc.x * iz + pl.intr.cx, pl.intr.fy * xc.y * iz + pl.intr.cy);
        if (at < 0) return;
        const float z = static_cast<float>(xc.z);
        uint32_t zb;
        std::memcpy(&zb, &z, sizeof zb);  // positive floats order like their bit patterns
        uint32_t old = bits_[at].load(std::memory_order_relaxed);
        while (zb > old && !bits_[at].compare_exchange_weak(old, zb, std::memory_order_relaxed)) {
        }
    }

    // Whether a sample in the 3x3 pixels around image point (u, v) hit deeper than z.
    bool deeper_near(double u, double v, double z) const {
        int col, row;
        if (!cell(u, v, col, row)) return false;
        for (int y = std::max(0, row - 1); y <= std::min(h_ - 1, row + 1); ++y)
            for (int x = std::max(0, col - 1); x <= std::min(w_ - 1, col + 1); ++x) {
                const uint32_t b = bits_[static_cast<size_t>(y) * w_ + x].load(std::memory_order_relaxed);
                float d;
                std::memcpy(&d, &b, sizeof d);
                if (d > z) return true;
            }
        return false;
    }

  private:
    // The column and row (band included) of image point (u, v); false where it is not a finite point.
    bool cell(double u, double v, int& col, int& row) const {
        if (!within_images(u) || !within_images(v)) return false;
        col = floor_int(u) + band_;
        row = floor_int(v) + band_;
        return true;
    }
    int pixel(double u, double v) const {  // its index in bits_, or -1 outside
        int col, row;
        if (!cell(u, v, col, row) || col < 0 || col >= w_ || row < 0 || row >= h_) return -1;
        return row * w_ + col;
    }

    int w_, h_, band_;
    std::unique_ptr<std::atomic<uint32_t>[]> bits_;
};

}  // namespace tigd
