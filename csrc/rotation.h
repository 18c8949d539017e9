// Rodrigues' formula and its Jacobian, for the render's own rotations
// (torchigd/rotations.py: rotation_matrices). The same coefficients and
// series as the torch formula there (axis_angle_to_matrix), which torch.func
// and torch.compile differentiate instead. One call does R and dR/dw, so the
// Python layer needs one autograd node per rotation tensor, not thirty.
#pragma once
#include <cmath>

namespace tigd {

// Below this angle (squared) Taylor series replace sin(t)/t and (1 - cos t)/t^2 (rotations.py: _SMALL2).
constexpr double kRodriguesSmall2 = 1e-8;

// R = I + a K + b K^2 with K = skew(w); J[9 i + 3 j + k] = dR_ij / dw_k. From
// skew(u) skew(v) = v u^T - (u . v) I, with s = |w|^2 and a', b' their s-derivatives:
// dR_ij/dw_k = 2 w_k (a' K_ij + b' K2_ij) + a dK_ij/dw_k + b (w_i d_jk + d_ik w_j - 2 w_k d_ij).
inline void rodrigues(const double w[3], double R[9], double J[27]) {
    const double s = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    double a, b, da, db;
    if (s < kRodriguesSmall2) {
        a = 1 - s / 6 + s * s / 120;
        b = 0.5 - s / 24 + s * s / 720;
        da = -1.0 / 6 + s / 60;
        db = -1.0 / 24 + s / 360;
    } else {
        const double th = std::sqrt(s), sn = std::sin(th), cs = std::cos(th);
        a = sn / th;
        b = (1 - cs) / s;
        da = (th * cs - sn) / (2 * th * s);
        db = (th * sn - 2 * (1 - cs)) / (2 * s * s);
    }
    const double K[9] = {0, -w[2], w[1], w[2], 0, -w[0], -w[1], w[0], 0};
    // dK/dw_k: dK[k][3 i + j]
    static constexpr double dK[3][9] = {{0, 0, 0, 0, 0, -1, 0, 1, 0}, {0, 0, 1, 0, 0, 0, -1, 0, 0},
                                        {0, -1, 0, 1, 0, 0, 0, 0, 0}};
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            const double d_ij = i == j ? 1.0 : 0.0;
            const double K2 = w[i] * w[j] - s * d_ij;
            R[3 * i + j] = d_ij + a * K[3 * i + j] + b * K2;
            for (int k = 0; k < 3; ++k) {
                const double sym = w[i] * (j == k) + (i == k) * w[j] - 2 * w[k] * d_ij;
                J[9 * i + 3 * j + k] = 2 * w[k] * (da * K[3 * i + j] + db * K2) + a * dK[k][3 * i + j] + b * sym;
            }
        }
}

}  // namespace tigd
