// Counter-based random numbers keyed by (seed, pixel, sample): the same key
// gives the same sample on any thread, which makes renders deterministic.
#pragma once
#include <cstdint>

namespace tigd {

inline uint64_t mix64(uint64_t z) {  // splitmix64 finaliser
    z += 0x9E3779B97F4A7C15ull;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

inline double to_unit(uint64_t bits) { return double(bits >> 11) * (1.0 / 9007199254740992.0); }

// Sample `s` of a pixel lies at frac(shift + s * alpha) in [0,1)^2: a rank-1
// lattice (the R2 sequence) stratifies any spp, and a per-pixel random shift
// (Cranley-Patterson rotation) keyed by (seed, pixel) keeps it unbiased and
// decorrelates pixels.
struct PixelShift {
    double x, y;
};

inline PixelShift pixel_shift(uint64_t seed, uint64_t pixel_key) {
    const uint64_t h = mix64(seed * 0xD1B54A32D192ED03ull ^ mix64(pixel_key));
    return {to_unit(h), to_unit(mix64(h ^ 0xA24BAED4963EE407ull))};
}

// Lattice: sample s is lattice point s. Mirrored: samples come in groups of
// four, lattice point s / 4 and its reflections about the pixel centre
// (through the centre, then in x, then in y). Each sample is still uniform
// over the pixel (unbiased), but a group's offsets from the centre cancel in
// every odd power of x or y: the filter derivative W' is odd, so its
// sample-to-sample noise (the filter-motion term's main noise where the
// radiance is smooth) mostly cancels within a group. 1 or 2 spp: the first
// members of a group (2 spp: an antithetic pair).
enum class PixelPattern : int { Lattice = 0, Mirrored = 1 };  // torchigd default: Mirrored

inline void pixel_sample(const PixelShift& shift, uint32_t s, PixelPattern pattern, double& ox, double& oy) {
    constexpr double a1 = 0.7548776662466927, a2 = 0.5698402909980532;
    const bool mirrored = pattern == PixelPattern::Mirrored;
    const uint32_t point = mirrored ? s >> 2 : s, member = mirrored ? s & 3u : 0u;
    const double fx = shift.x + a1 * point, fy = shift.y + a2 * point;
    const double x = fx - static_cast<double>(static_cast<int64_t>(fx));  // fx >= 0: truncation is floor
    const double y = fy - static_cast<double>(static_cast<int64_t>(fy));
    ox = (member == 1 || member == 2) ? 1.0 - x : x;  // selects, no branches: pixel_samples vectorises
    oy = (member == 1 || member == 3) ? 1.0 - y : y;
}

// Samples s0 .. s0 + n - 1 of one pixel (its offsets in ox, oy), in SIMD lanes.
inline void pixel_samples(const PixelShift& shift, uint32_t s0, int n, PixelPattern pattern, double* ox, double* oy) {
    for (int i = 0; i < n; ++i) pixel_sample(shift, s0 + static_cast<uint32_t>(i), pattern, ox[i], oy[i]);
}

}  // namespace tigd
