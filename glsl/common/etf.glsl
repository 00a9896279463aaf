// SPDX-License-Identifier: MIT OR Apache-2.0
// Elliptical transfer functions in feature space and their analytic segment integral
// (Wang et al. 2011, eqs. 10–11) in float. Pure functions; the including shader declares
// the storage buffer, e.g.
//     layout(std430, set = 0, binding = N) readonly buffer Etfs { Etf etfs[]; };
//
// Spaces: x = normalized feature (value', gradient'); z = W (x − μ) whitened, |z|² the
// quadratic form. Lengths d in length units (the smallest voxel spacing, docs/formats.md).
//
// Mirrored operation for operation by `voxmix::tf::shader` (f32 emulation, tested against
// the f64 code in `voxmix::tf::etf`, whose docs derive the three branches).
#ifndef VX_ETF_GLSL
#define VX_ETF_GLSL

#include "erf.glsl"

// std430 layout, 48 bytes, alignment 16, array stride 48; mirror: voxmix::tf::EtfGpu.
//   0 vec2 mean | 8 whiten_xx | 12 whiten_yx | 16 whiten_yy | 20 opacity | 24 cull_q |
//   28 pad1 | 32 vec3 color | 44 pad2
// W = L⁻¹ with Σ = L Lᵀ (lower triangular); opacity = peak extinction per unit length,
// 0 for an invisible ETF. cull_q: squared whitened distance beyond which a segment counts as
// 0 — VX_ETF_Q_CUTOFF (f32 underflow), or less where a renderer's skip bound allows it.
struct Etf {
    vec2 mean;
    float whiten_xx;
    float whiten_yx;
    float whiten_yy;
    float opacity;
    float cull_q;
    float pad1;
    vec3 color;
    float pad2;
};

const float VX_ETF_SERIES_KAPPA = 1.0; // series branch while s·(1 + |u_m|) ≤ this
// Series terms in float: the 5th term is below 2.3e-8 of the first inside the branch, so four
// reach f32 accuracy (the f64 code in tf::etf keeps more).
const int VX_ETF_SERIES_TERMS = 4;
const float VX_ETF_Z_HUGE = 1e18;
const float VX_ETF_Q_CUTOFF = 175.0;  // e^{-87.5}: below the smallest normal float      // whitened radius treated as "Gaussian is 0"

// z = W (x − μ).
vec2 etf_whiten(Etf e, vec2 x) {
    vec2 d = x - e.mean;
    return vec2(e.whiten_xx * d.x, e.whiten_yx * d.x + e.whiten_yy * d.y);
}

// τ(x) = opacity·exp(−½|z|²), extinction per unit length.
float etf_extinction(Etf e, vec2 x) {
    vec2 z = etf_whiten(e, x);
    return e.opacity * exp(-0.5 * (z.x * z.x + z.y * z.y));
}

// M = ∫₀¹ exp(−½|z_f + t(z_b − z_f)|²) dt, in [0, 1]; 0 where |z|² > q_cut on the whole
// segment.
float etf_gauss_segment_mean_cut(vec2 zf, vec2 zb, float q_cut) {
    if (!(abs(zf.x) < VX_ETF_Z_HUGE && abs(zf.y) < VX_ETF_Z_HUGE
          && abs(zb.x) < VX_ETF_Z_HUGE && abs(zb.y) < VX_ETF_Z_HUGE)) {
        return 0.0;
    }
    vec2 w = zb - zf;
    float s = sqrt(w.x * w.x + w.y * w.y);
    vec2 zm = 0.5 * (zf + zb);
    float qm = zm.x * zm.x + zm.y * zm.y;
    if (s == 0.0) {
        return exp(-0.5 * qm);
    }
    vec2 dir = w / s;
    float um = zm.x * dir.x + zm.y * dir.y;
    // Far from the ETF along the whole segment (|z|² > q_cut at its closest point, the
    // perpendicular foot or an end): with q_cut = VX_ETF_Q_CUTOFF the integrand underflows
    // f32 everywhere, so skip the erf/series work. Most (ETF, segment) pairs of a scene are of
    // this kind.
    float c0 = zf.x * dir.x + zf.y * dir.y;
    float c1 = zb.x * dir.x + zb.y * dir.y;
    float cp = zm.x * dir.y - zm.y * dir.x;
    float cu = c0 > 0.0 ? c0 : (c1 < 0.0 ? c1 : 0.0);
    if (cp * cp + cu * cu > q_cut) {
        return 0.0;
    }
    if (s * (1.0 + abs(um)) <= VX_ETF_SERIES_KAPPA) {
        // Midpoint Taylor series: exp(−½|z_m|²)·Σ He_2k(u_m)(s/2)^2k/(2k+1)!, with
        // g_n = He_n(u_m)(s/2)^n from g_{n+1} = a g_n − n b g_{n−1}.
        float h = 0.5 * s;
        float a = h * um;
        float b = h * h;
        float g_prev = 1.0;
        float g = a;
        float sum = 1.0;
        float inv_fact = 1.0;
        for (int k = 1; k <= VX_ETF_SERIES_TERMS; ++k) {
            float n = float(2 * k - 1);
            float g_even = a * g - n * b * g_prev;
            float g_odd = a * g_even - (n + 1.0) * b * g;
            inv_fact /= float((2 * k) * (2 * k + 1));
            sum += g_even * inv_fact;
            g_prev = g_even;
            g = g_odd;
        }
        return exp(-0.5 * qm) * max(sum, 0.0);
    }
    float u0 = zf.x * dir.x + zf.y * dir.y;
    float u1 = zb.x * dir.x + zb.y * dir.y;
    float hp = 0.5 * ((zf.x * dir.y - zf.y * dir.x) + (zb.x * dir.y - zb.y * dir.x));
    float h2 = hp * hp;
    const float FRAC_1_SQRT_2 = 0.707106769;
    // Both branches need erfcx at two non-negative arguments: one vectorized, branch-free
    // evaluation (vx_erfcx2) keeps the shader small: the march loop inlines this function
    // once per visible ETF, and four inlined piecewise erf/erfcx calls would be much larger.
    bool same_tail = (u0 >= 0.0 || u1 <= 0.0);
    float near_u = (u0 >= 0.0) ? u0 : -u1;
    vec2 ab = same_tail ? vec2(near_u, (u0 >= 0.0) ? u1 : -u0) * FRAC_1_SQRT_2
                        : vec2(u1, -u0) * FRAC_1_SQRT_2;
    vec2 ex = vx_erfcx2(ab);
    // Same tail: erfc difference through erfcx, common exponential merged:
    //     exp(−½(h² + u_near²))·(erfcx(a) − e^{−δ}·erfcx(b)), δ = b² − a².
    // Straddle: a sum of two positive erf values, erf = 1 − erfcx·e^{−x²}; the sum is
    // ≥ erf(κ/(2√2)) here (long segments only), so the subtractions lose nothing.
    // The two exponentials of either branch are one vec2 exp (a SIMD vector whose lanes take
    // both branches pays for each exp once).
    float delta = (ab.y - ab.x) * (ab.y + ab.x);
    vec2 ee = exp(same_tail ? vec2(-delta, -0.5 * (h2 + near_u * near_u)) : -ab * ab);
    float integral = same_tail ? ee.y * max(ex.x - ee.x * ex.y, 0.0)
                               : exp(-0.5 * h2) * ((1.0 - ex.x * ee.x) + (1.0 - ex.y * ee.y));
    const float SQRT_FRAC_PI_2 = 1.25331414;
    return min(SQRT_FRAC_PI_2 * integral / s, 1.0);
}

// M with the f32 underflow cut-off only.
float etf_gauss_segment_mean(vec2 zf, vec2 zb) {
    return etf_gauss_segment_mean_cut(zf, zb, VX_ETF_Q_CUTOFF);
}

// Optical depth of one ETF over a segment of length d whose features move linearly
// from xf to xb.
float etf_segment_optical_depth(Etf e, vec2 xf, vec2 xb, float d) {
    if (!(d > 0.0) || e.opacity == 0.0) {
        return 0.0;
    }
    return e.opacity * d * etf_gauss_segment_mean(etf_whiten(e, xf), etf_whiten(e, xb));
}

// The same from whitened end points (z = W(x − μ)), so a ray caster whitens each sample
// once per ETF and reuses it as the next segment's front; segments beyond e.cull_q count 0.
float etf_segment_optical_depth_whitened(Etf e, vec2 zf, vec2 zb, float d) {
    if (!(d > 0.0) || e.opacity == 0.0) {
        return 0.0;
    }
    return e.opacity * d * etf_gauss_segment_mean_cut(zf, zb, min(e.cull_q, VX_ETF_Q_CUTOFF));
}

// (1 − e^{−r})/r, → 1 as r → 0. GLSL has no expm1 and 1 − exp(−r) would lose log10(1/r)
// digits to the device exp's rounding, so r < 0.5 uses the Taylor series to (−r)^8/9!.
float vx_one_minus_exp_neg_over(float r) {
    if (r < 0.5) {
        return 1.0 - r * (1.0 / 2.0 - r * (1.0 / 6.0 - r * (1.0 / 24.0 - r * (1.0 / 120.0
               - r * (1.0 / 720.0 - r * (1.0 / 5040.0 - r * (1.0 / 40320.0 - r * (1.0 / 362880.0))))))));
    }
    return (1.0 - exp(-r)) / r;
}

// Pre-integrated emission of a segment entered with transmittance 1, from its total
// optical depth R = Σ R_j and depth-weighted colour Σ R_j c_j: (1 − e^{−R})·Σ R_j c_j / R.
vec3 etf_segment_emission(float depth, vec3 depth_weighted_color) {
    return depth_weighted_color * vx_one_minus_exp_neg_over(depth);
}

#endif // VX_ETF_GLSL
