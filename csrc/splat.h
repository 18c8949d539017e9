// Filter footprints and image access: where a sample's value lands (the
// forward splat), and what a sample sees of an image gradient (the reverse
// gather). The weights W_j are those of filter.h; sample_eval.h decides the
// values.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>

#include "filter.h"
#include "params.h"

namespace tigd {

// Filter taps of a sample in both image axes.
struct Footprint {
    FilterTaps x, y;
    Footprint(const Filter& f, double u, double v) {
        if (f.kind != FilterKind::Gaussian) {
            x.compute(f, u);
            y.compute(f, v);
            return;
        }
        double in[4], out[4];  // both axes' exponentials in one 4-wide exp
        const bool ox = x.gaussian_start(f, u, in), oy = y.gaussian_start(f, v, in + 2);
        fast_exp_n<4>(in, out);
        if (ox) x.gaussian_finish(f, u, out);
        if (oy) y.gaussian_finish(f, v, out + 2);
    }
};

// Rows [row0, row1) of an image of width `width` with `stride` values a
// pixel (a whole image, or the private strip of one band of samples).
struct ImageView {
    double* data;
    int width, row0, row1, stride;
    double* pixel(int row, int col) const {
        return data + static_cast<size_t>(stride) * (static_cast<size_t>(row - row0) * width + col);
    }
};

// Calls f(row, col, w, dw/du, dw/dv) for every pixel of the footprint with
// row in [row0, row1) and col in [0, width) (the tap ranges are clipped once).
template <class F>
inline void for_each_tap(const Footprint& fp, int row0, int row1, int width, F&& f) {
    const int iy0 = std::max(0, row0 - fp.y.first), iy1 = std::min(fp.y.count, row1 - fp.y.first);
    const int ix0 = std::max(0, -fp.x.first), ix1 = std::min(fp.x.count, width - fp.x.first);
    for (int iy = iy0; iy < iy1; ++iy) {
        const int row = fp.y.first + iy;
        const double wy = fp.y.w[iy], dwy = fp.y.dw[iy];
        for (int ix = ix0; ix < ix1; ++ix) f(row, fp.x.first + ix, wy * fp.x.w[ix], wy * fp.x.dw[ix], dwy * fp.x.w[ix]);
    }
}

// Adds W_j * value[c] to every pixel j of `img` the filter reaches (img.stride values).
inline void splat_values(const Footprint& fp, const double* value, const ImageView& img) {
    const int iy0 = std::max(0, img.row0 - fp.y.first), iy1 = std::min(fp.y.count, img.row1 - fp.y.first);
    const int ix0 = std::max(0, -fp.x.first), ix1 = std::min(fp.x.count, img.width - fp.x.first);
    if (iy0 >= iy1 || ix0 >= ix1) return;
    const int C = img.stride;
    for (int iy = iy0; iy < iy1; ++iy) {
        double* row = img.pixel(fp.y.first + iy, fp.x.first);
        const double wy = fp.y.w[iy];
        if (C == 3) {  // rgb alone, the common case: unrolled
            const double v0 = wy * value[0], v1 = wy * value[1], v2 = wy * value[2];
            for (int ix = ix0; ix < ix1; ++ix) {
                double* px = row + 3 * ix;
                const double wx = fp.x.w[ix];
                px[0] += wx * v0;
                px[1] += wx * v1;
                px[2] += wx * v2;
            }
        } else {
            for (int ix = ix0; ix < ix1; ++ix) {
                double* px = row + C * ix;
                const double w = wy * fp.x.w[ix];
                for (int c = 0; c < C; ++c) px[c] += w * value[c];
            }
        }
    }
}

// G_c = sum_j grad[j, c] W_j and, when wanted, its derivatives along u and v.
struct Gathered {
    double G[Channels::kMax] = {}, Gu[Channels::kMax] = {}, Gv[Channels::kMax] = {};
};
// gather() with C channels (fixed at compile time when kC > 0): per row the sums over
// its taps (in registers), then the rows.
template <int kC>
inline Gathered gather_rows(const Footprint& fp, const double* grad_image, int width, int height, int C, bool slopes) {
    if (kC > 0) C = kC;
    constexpr int kN = kC > 0 ? kC : Channels::kMax;
    Gathered out;
    const int iy0 = std::max(0, -fp.y.first), iy1 = std::min(fp.y.count, height - fp.y.first);
    const int ix0 = std::max(0, -fp.x.first), ix1 = std::min(fp.x.count, width - fp.x.first);
    double G[kN] = {}, Gu[kN] = {}, Gv[kN] = {};
    for (int iy = iy0; iy < iy1; ++iy) {
        const double* row = grad_image + static_cast<size_t>(C) * (static_cast<size_t>(fp.y.first + iy) * width + fp.x.first);
        const double wy = fp.y.w[iy], dwy = fp.y.dw[iy];
        double r[kN] = {}, q[kN] = {};  // sum_x g w_x, sum_x g dw_x
        for (int ix = ix0; ix < ix1; ++ix) {
            const double* g = row + C * ix;
            const double wx = fp.x.w[ix], dwx = fp.x.dw[ix];
            for (int c = 0; c < C; ++c) {
                r[c] += g[c] * wx;
                q[c] += g[c] * dwx;
            }
        }
        for (int c = 0; c < C; ++c) {
            G[c] += wy * r[c];
            Gu[c] += wy * q[c];
            Gv[c] += dwy * r[c];
        }
    }
    for (int c = 0; c < C; ++c) {
        out.G[c] = G[c];
        if (slopes) {
            out.Gu[c] = Gu[c];
            out.Gv[c] = Gv[c];
        }
    }
    return out;
}
inline Gathered gather(const Footprint& fp, const double* grad_image, int width, int height, int C, bool slopes) {
    switch (C) {  // the common channel sets at compile time: rgb, + mask or depth, + both, + normal
        case 3: return gather_rows<3>(fp, grad_image, width, height, C, slopes);
        case 4: return gather_rows<4>(fp, grad_image, width, height, C, slopes);
        case 5: return gather_rows<5>(fp, grad_image, width, height, C, slopes);
        case 6: return gather_rows<6>(fp, grad_image, width, height, C, slopes);
        default: return gather_rows<0>(fp, grad_image, width, height, C, slopes);
    }
}

// Filter weights of up to kWindowRun samples over one window of pixels, in
// SIMD lanes (structure of arrays: w[t][i] is sample i's weight in pixel x0 + t).
// Every sample inside pixel p reaches only the pixels p - b .. p + b (b =
// Filter::band()): the window of 2b+1 <= kWindowMax pixels from x0 = p - b.
constexpr int kWindowRun = 16, kWindowMax = 5;
using WindowTaps = double[kWindowMax][kWindowRun];

// w[t][i]: the weight of sample i < n (at u[i]) in pixel x0 + t, t < 2b+1, and with
// kSlopes dw[t][i], its derivative along u. The first kLanes lanes are computed
// (fixed-length loops vectorise fully); lanes past n repeat sample n - 1 and are not read.
template <int kLanes = kWindowRun, bool kSlopes = false>
inline void window_taps(const Filter& f, int x0, const double* u_in, int n, WindowTaps& w, WindowTaps* dw = nullptr) {
    static_assert(kLanes <= kWindowRun, "window_taps: more lanes than a WindowTaps row");
    const int nw = 2 * f.band() + 1;
    alignas(64) double u[kLanes];
    for (int i = 0; i < kLanes; ++i) u[i] = u_in[i < n ? i : n - 1];
    if (f.kind != FilterKind::Gaussian) {
        for (int t = 0; t < nw; ++t)
            for (int i = 0; i < kLanes; ++i) {  // every lane, as below: no lane left unset
                double dws;
                f.eval(x0 + t + 0.5 - u[i], w[t][i], dws);
                if (kSlopes) (*dw)[t][i] = -dws;  // d/du of w(p + 0.5 - u)
            }
        return;
    }
    // the Gaussian's recurrence (Filter::gaussian_*) from the window's first pixel, all samples at
    // once; on a local copy of the filter, which the stores to w cannot alias (so the loops vectorise)
    const Filter g = f;
    alignas(64) double s[kLanes], x[2 * kLanes], y[2 * kLanes];
    for (int i = 0; i < kLanes; ++i) {
        s[i] = x0 + 0.5 - u[i];
        g.gaussian_exponents(s[i], x[i], x[kLanes + i]);
    }
    fast_exp_n<2 * kLanes>(x, y);
    double* e = y;
    double* c = y + kLanes;
    for (int t = 0; t < nw; ++t) {
        double* wt = w[t];
        double* dwt = kSlopes ? (*dw)[t] : nullptr;
        for (int i = 0; i < kLanes; ++i) {
            wt[i] = g.gaussian_weight(s[i], e[i]);
            if (kSlopes) dwt[i] = g.gaussian_slope(s[i], e[i]);
            g.gaussian_next(e[i], c[i]);
            s[i] += 1.0;
        }
    }
}

// gather() with slopes for n <= kLanes samples inside pixel (px, py), together: their
// taps in SIMD lanes (window_taps) and the image's window of that pixel read once.
// G[c][i], Gu[c][i], Gv[c][i]: sample i's G_c and its derivatives along u and v (C
// fixed at compile time when kC > 0).
template <int kLanes, int kC>
inline void gather_run(const Filter& f, int px, int py, const double* u, const double* v, int n,
                       const double* grad_image, int width, int height, int C, double (*G)[kWindowRun],
                       double (*Gu)[kWindowRun], double (*Gv)[kWindowRun]) {
    if (kC > 0) C = kC;
    const int b = f.band(), nw = 2 * b + 1, x0 = px - b, y0 = py - b;
    for (int c = 0; c < C; ++c)
        for (int i = 0; i < kLanes; ++i) G[c][i] = Gu[c][i] = Gv[c][i] = 0.0;
    const int r0 = std::max(0, -y0), r1 = std::min(nw, height - y0);
    const int c0 = std::max(0, -x0), c1 = std::min(nw, width - x0);
    if (r0 >= r1 || c0 >= c1) return;
    alignas(64) WindowTaps wx, dwx, wy, dwy;
    window_taps<kLanes, true>(f, x0, u, n, wx, &dwx);
    window_taps<kLanes, true>(f, y0, v, n, wy, &dwy);
    for (int r = r0; r < r1; ++r) {
        const double* row = grad_image + static_cast<size_t>(C) * (static_cast<size_t>(y0 + r) * width + x0);
        for (int ch = 0; ch < C; ++ch) {
            alignas(64) double R[kLanes] = {}, Q[kLanes] = {};  // sum over the row's pixels of g w_x, g dw_x
            for (int col = c0; col < c1; ++col) {
                const double g = row[C * col + ch];
                for (int i = 0; i < kLanes; ++i) {
                    R[i] += g * wx[col][i];
                    Q[i] += g * dwx[col][i];
                }
            }
            for (int i = 0; i < kLanes; ++i) {
                G[ch][i] += wy[r][i] * R[i];
                Gu[ch][i] += wy[r][i] * Q[i];
                Gv[ch][i] += dwy[r][i] * R[i];
            }
        }
    }
}

// The forward splat of many samples, summed per pixel before the image is
// touched. Every sample inside pixel (px, py) reaches only the pixels of its
// window, (2b+1)^2 of them around it (b = Filter::band()), so the samples a
// pixel gets in a row (16 to a packet at spp >= 16; below that, spp of them,
// a packet apart) share one tile: their taps are computed together (SIMD
// across the samples), their W_j * value summed in the tile, and the tile
// added to the image once. Sixteen slots, one per pixel of a 4x4 block (the
// packets of spp < 16), collect pixels in parallel. Sums run in sample order:
// the same image on any thread count.
class PixelTiles {
  public:
    static constexpr int kRun = kWindowRun;  // samples a slot holds before it is added
    static constexpr int kWindow = kWindowMax;
    static constexpr int kPStride = 56;  // >= kWindow * Channels::kMax, rows 64-byte aligned

    PixelTiles(const Filter& f, int channels) : f_(f), C_(channels), b_(f.band()) {
        if (2 * b_ + 1 > kWindow || channels > Channels::kMax) throw std::logic_error("PixelTiles: window too wide");
    }
    // value: the sample's C values (already weighted), splatted at (u, v).
    void add(double u, double v, const double* value, const ImageView& img) {
        if (!within_images(u) || !within_images(v)) return;  // reaches no pixel
        const int px = floor_int(u), py = floor_int(v);
        Slot& s = slot_[(px & 3) | (py & 3) << 2];
        if (s.n && (s.px != px || s.py != py || s.n == kRun)) flush(s, img);
        s.px = px;
        s.py = py;
        s.u[s.n] = u;
        s.v[s.n] = v;
        std::copy(value, value + C_, s.value + s.n * C_);
        ++s.n;
    }
    // Adds what the slots still hold (before the image is read).
    void flush_all(const ImageView& img) {
        for (Slot& s : slot_)
            if (s.n) flush(s, img);
    }

  private:
    struct Slot {
        int n = 0, px = 0, py = 0;
        double u[kRun], v[kRun];
        double value[kRun * Channels::kMax];  // C values a sample
    };

    void flush(Slot& s, const ImageView& img) {
        const int n = s.n, nw = 2 * b_ + 1, C = C_, x0 = s.px - b_, y0 = s.py - b_;
        s.n = 0;
        // the window's rows and columns inside the view
        const int r0 = std::max(0, img.row0 - y0), r1 = std::min(nw, img.row1 - y0);
        const int c0 = std::max(0, -x0), c1 = std::min(nw, img.width - x0);
        if (r0 >= r1 || c0 >= c1) return;
        alignas(64) WindowTaps wx, wy;
        window_taps(f_, x0, s.u, n, wx);
        window_taps(f_, y0, s.v, n, wy);
        // P[i][j C + ch] = w_x,j(i) value_ch(i); the tile's row r is sum_i w_y,r(i) P[i]
        const int Q = (c1 - c0) * C, Q4 = (Q + 3) / 4 * 4;  // columns, and rounded up to whole vectors
        alignas(64) double P[kRun][kPStride];
        if (C == 3) {
            fill_products<3>(n, c0, c1, wx, s.value, P);
        } else {
            fill_products<0>(n, c0, c1, wx, s.value, P, C);
        }
        for (int i = 0; i < n; ++i)
            for (int q = Q; q < Q4; ++q) P[i][q] = 0.0;  // padding up to whole vectors
        for (int r = r0; r < r1; ++r) {
            double* dst = img.pixel(y0 + r, x0 + c0);
            switch (Q4 / 4) {  // the row's sums in vector registers (the whole window: 3, 4, 5, 6 channels)
                case 4: add_row<4>(n, wy[r], P, Q, dst); break;
                case 5: add_row<5>(n, wy[r], P, Q, dst); break;
                case 7: add_row<7>(n, wy[r], P, Q, dst); break;
                case 8: add_row<8>(n, wy[r], P, Q, dst); break;
                default: add_row<0>(n, wy[r], P, Q, dst);
            }
        }
    }

    // P[i][(j - c0) C + ch] = wx[j][i] value[i C + ch] (C fixed at compile time when kC > 0).
    template <int kC>
    static void fill_products(int n, int c0, int c1, const WindowTaps& wx, const double* value,
                              double (*P)[kPStride], int C = kC) {
        if (kC > 0) C = kC;
        for (int i = 0; i < n; ++i) {
            const double* v = value + i * C;
            double* out = P[i];
            for (int j = c0; j < c1; ++j, out += C)
                for (int ch = 0; ch < C; ++ch) out[ch] = wx[j][i] * v[ch];
        }
    }

    // dst[q] += sum_i w[i] P[i][q], q < Q, in 4-wide vectors over the padded columns: kV of them
    // fixed at compile time (they stay in registers), or kV = 0: as many as Q needs.
    template <int kV>
    static void add_row(int n, const double* w, const double (*P)[kPStride], int Q, double* dst) {
        typedef double v4d __attribute__((vector_size(32)));
        constexpr int kMaxV = kPStride / 4;
        const int nv = kV > 0 ? kV : (Q + 3) / 4;
        v4d acc[kV > 0 ? kV : kMaxV];
        for (int k = 0; k < nv; ++k) acc[k] = v4d{0, 0, 0, 0};
        for (int i = 0; i < n; ++i) {
            const v4d* row = reinterpret_cast<const v4d*>(P[i]);
            for (int k = 0; k < nv; ++k) acc[k] += w[i] * row[k];
        }
        double out[4 * (kV > 0 ? kV : kMaxV)];
        std::memcpy(out, acc, sizeof(double) * 4 * nv);
        for (int q = 0; q < Q; ++q) dst[q] += out[q];
    }

    const Filter& f_;
    int C_, b_;
    Slot slot_[16];
};

}  // namespace tigd
