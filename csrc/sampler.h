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

// Position of sample `s` inside pixel `pixel_key`, in [0,1)^2. A rank-1 lattice
// (the R2 sequence) stratifies any spp; a per-pixel random shift
// (Cranley-Patterson rotation) keeps it unbiased and decorrelates pixels.
inline void pixel_sample(uint64_t seed, uint64_t pixel_key, uint32_t s, double& ox, double& oy) {
    const uint64_t h = mix64(seed * 0xD1B54A32D192ED03ull ^ mix64(pixel_key));
    const double shift_x = to_unit(h);
    const double shift_y = to_unit(mix64(h ^ 0xA24BAED4963EE407ull));
    constexpr double a1 = 0.7548776662466927, a2 = 0.5698402909980532;
    double fx = shift_x + a1 * s, fy = shift_y + a2 * s;
    ox = fx - static_cast<double>(static_cast<uint64_t>(fx));
    oy = fy - static_cast<double>(static_cast<uint64_t>(fy));
}

}  // namespace tigd
