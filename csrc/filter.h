// Separable pixel reconstruction filters W(u) = w(dx) w(dy), each normalised
// so that the 2D integral is 1 (METHOD.md section 1).
#pragma once
#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>

namespace tigd {

// floor(x) for |x| < 2^31 in integer arithmetic (std::floor is a libm call on baseline x86-64).
inline int floor_int(double x) {
    const int i = static_cast<int>(x);
    return i - (x < static_cast<double>(i));
}

// exp(x) for x in [-700, 700], within a few ulp of std::exp and several times
// faster (no errno, no special cases): x = n ln2 + r with |r| <= ln2 / 2
// (Cody-Waite, ln2 in two parts), exp(r) by its Taylor series to degree 11
// (truncation below 2e-16), times 2^n built in the exponent bits. A sample's
// Gaussian taps need four: fast_exp_n<4> evaluates them together (a pixel's
// run of 16 samples in splat.h: fast_exp_n<32> per axis).
inline double fast_exp_lane(double x) {
    const double t = x * 1.4426950408889634;
    // round to nearest in integer arithmetic: std::nearbyint is a libm call on baseline x86-64
    const int64_t ni = static_cast<int64_t>(t + (t >= 0 ? 0.5 : -0.5));
    const double n = static_cast<double>(ni);
    const double r = (x - n * 0.693147180369123816490) - n * 1.90821492927058770002e-10;
    double p = 1.0 / 39916800.0;
    p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0;
    p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    const int64_t bits = (ni + 1023) << 52;
    double scale;
    std::memcpy(&scale, &bits, sizeof(scale));
    return p * scale;
}

// N at once, branch-free: the compiler evaluates the polynomials in SIMD lanes
template <int N>
inline void fast_exp_n(const double* x, double* y) {
    for (int i = 0; i < N; ++i) y[i] = fast_exp_lane(x[i]);
}

inline double fast_exp(double x) {
    double y;
    fast_exp_n<1>(&x, &y);
    return y;
}

// Whether an image coordinate can reach any pixel: a point near the camera plane
// projects arbitrarily far outside every image (and past int range).
inline bool within_images(double u) { return std::fabs(u) < 1e9; }

enum class FilterKind { Box = 0, Tent = 1, Gaussian = 2 };

struct Filter {
    FilterKind kind = FilterKind::Gaussian;
    double radius = 2.0;
    double sigma = 0.5;
    double tail = 0.0;   // gaussian value at the radius, subtracted so w is continuous
    double norm = 1.0;   // 1 / integral of the 1D profile
    double step = 0.0;   // gaussian: exp(-1 / sigma^2), the ratio of consecutive taps' ratios
    double a = 0.0;      // gaussian: 1 / (2 sigma^2), once (a division per tap is as slow as the tap)

    // The Gaussian's taps by recurrence along pixels s, s + 1, ... (s = p + 0.5 - u):
    // exp(-a (s+1)^2) = exp(-a s^2) exp(-a (2 s + 1)), the second factor itself
    // shrinking by `step` a pixel; so two exp() per axis instead of one per tap.
    // gaussian_exponents: the arguments of the two exp() at the first pixel;
    // gaussian_weight, gaussian_slope: w and dw/du at s, given e = exp(-a s^2);
    // gaussian_next: e and its factor c moved one pixel on.
    void gaussian_exponents(double s, double& e_arg, double& c_arg) const {
        e_arg = -a * s * s;
        c_arg = -a * (2 * s + 1);
    }
    double gaussian_weight(double s, double e) const { return s > -radius && s < radius ? norm * (e - tail) : 0.0; }
    double gaussian_slope(double s, double e) const { return s > -radius && s < radius ? norm * e * s * (2 * a) : 0.0; }
    void gaussian_next(double& e, double& c) const {
        e *= c;
        c *= step;
    }

    static Filter make(int kind_id) {
        Filter f;
        f.kind = static_cast<FilterKind>(kind_id);
        switch (f.kind) {
            case FilterKind::Box: f.radius = 0.5; f.norm = 1.0; break;
            case FilterKind::Tent: f.radius = 1.0; f.norm = 1.0; break;
            case FilterKind::Gaussian: {
                f.radius = 2.0;
                f.sigma = 0.5;
                f.tail = std::exp(-f.radius * f.radius / (2 * f.sigma * f.sigma));
                f.step = std::exp(-1.0 / (f.sigma * f.sigma));
                f.a = 1.0 / (2 * f.sigma * f.sigma);
                const double integral = f.sigma * std::sqrt(2 * M_PI) * std::erf(f.radius / (f.sigma * std::sqrt(2.0))) -
                                        2 * f.radius * f.tail;
                f.norm = 1.0 / integral;
                break;
            }
            default: throw std::invalid_argument("unknown filter id " + std::to_string(kind_id));
        }
        return f;
    }

    // Pixels of margin outside the image whose samples still reach it.
    int band() const { return static_cast<int>(std::ceil(radius - 0.5)); }

    // 1D profile w(s) and its derivative dw/ds; zero outside (-radius, radius).
    void eval(double s, double& w, double& dw) const {
        const double a = std::fabs(s);
        if (a >= radius) { w = 0; dw = 0; return; }
        switch (kind) {
            case FilterKind::Box: w = norm; dw = 0; return;
            case FilterKind::Tent: w = norm * (1 - a); dw = s > 0 ? -norm : norm; return;
            default: {
                const double e = fast_exp(-s * s / (2 * sigma * sigma));
                w = norm * (e - tail);
                dw = -norm * e * s / (sigma * sigma);
                return;
            }
        }
    }
};

// The pixels (along one axis) that a sample at continuous position `u`
// reaches, with weights and derivatives with respect to u. At most 4 taps
// for radius 2.
struct FilterTaps {
    static constexpr int kMax = 5;
    int first = 0, count = 0;
    double w[kMax], dw[kMax];

    // Resets the taps and sets `first`, the first pixel reached; false when u is
    // far outside any image (a point near the camera plane), which no tap reaches.
    bool begin(const Filter& f, double u) {
        count = 0;
        first = 0;
        if (!within_images(u)) return false;
        first = floor_int(u - 0.5 - f.radius) + 1;
        return true;
    }

    // The Gaussian's taps (Filter::gaussian_*) in two steps, so that a footprint's two
    // axes share one 4-wide exp (this is the hot path of splatting). Pixel p has
    // centre p + 0.5 and is reached when |p + 0.5 - u| < radius.
    // gaussian_start: `first` and the two exponents (false: no taps);
    // gaussian_finish: the taps from the two exponentials.
    bool gaussian_start(const Filter& f, double u, double* exponents) {
        exponents[0] = exponents[1] = 0;
        if (!begin(f, u)) return false;
        f.gaussian_exponents(first + 0.5 - u, exponents[0], exponents[1]);
        return true;
    }
    void gaussian_finish(const Filter& f, double u, const double* e_c) {
        double s = first + 0.5 - u, e = e_c[0], c = e_c[1];
        for (; s < f.radius && count < kMax; s += 1.0, ++count) {
            w[count] = f.gaussian_weight(s, e);
            dw[count] = f.gaussian_slope(s, e);  // d/du of w(s), s = p + 0.5 - u
            f.gaussian_next(e, c);
        }
    }

    void compute(const Filter& f, double u) {
        if (f.kind == FilterKind::Gaussian) {
            double x[2], y[2];
            if (!gaussian_start(f, u, x)) return;
            fast_exp_n<2>(x, y);
            gaussian_finish(f, u, y);
            return;
        }
        if (!begin(f, u)) return;
        for (int p = first; p + 0.5 - u < f.radius && count < kMax; ++p, ++count) {
            double wi, dwi;
            f.eval(p + 0.5 - u, wi, dwi);
            w[count] = wi;
            dw[count] = -dwi;  // d/du of w(p + 0.5 - u)
        }
    }
};

}  // namespace tigd
