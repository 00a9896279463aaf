// SPDX-License-Identifier: MIT OR Apache-2.0
// erf, erfc and erfcx(x) = exp(x²)·erfc(x) in float (GLSL has no erf). Pure functions.
//
// W. J. Cody's rational Chebyshev approximations (Math. Comp. 23, 1969; netlib SPECFUN
// CALERF), the f64 coefficients rounded to float, three ranges: |x| ≤ 0.46875 (erf
// rational in x²), ≤ 4 (erfcx rational in x), > 4 (asymptotic rational in 1/x²). exp(−x²)
// is formed as exp(−x̃²)·exp(−(x−x̃)(x+x̃)), x̃ = trunc(16x)/16, so x² is not rounded into
// the exponent. Mirrored operation for operation by `voxmix::tf::shader::{erf_f32,
// erfc_f32, erfcx_f32}`; `tests/tf_erf.rs` bounds the emulation (with Rust's f32 exp,
// ≤ 1 ulp): erf absolute error 2e-7, erfc relative error 1e-6 for x ∈ [−3, 9], erfcx
// relative error 1e-6 for x ∈ [−3, 1e6]. A Vulkan exp is allowed (3 + 2|x|) ulp, which adds up to
// (3 + 2x²)·6e-8 relative to erfc(x) (≤ 1e-5 at x = 9, where erfc is ~1e-37).
#ifndef VX_ERF_GLSL
#define VX_ERF_GLSL

const float VX_ERF_A[5] = float[](3.16112375, 113.864151, 377.485229, 3209.37769, 0.185777709);
const float VX_ERF_B[4] = float[](23.6012917, 244.024643, 1282.61658, 2844.23682);
const float VX_ERF_C[9] = float[](0.56418848, 8.8831501, 66.119194, 298.635132, 881.952209, 1712.04761, 2051.07837, 1230.33936, 2.15311537e-08);
const float VX_ERF_D[8] = float[](15.7449265, 117.693954, 537.181091, 1621.38953, 3290.79932, 4362.61914, 3439.36768, 1230.33936);
const float VX_ERF_P[6] = float[](0.305326641, 0.360344887, 0.12578173, 0.0160837844, 0.000658749137, 0.0163153876);
const float VX_ERF_Q[5] = float[](2.56852031, 1.87295282, 0.527905107, 0.060518343, 0.00233520498);

const float VX_FRAC_1_SQRT_PI = 0.564189583;
const float VX_ERF_THRESH = 0.46875;
const float VX_ERF_XBIG = 9.194;   // erfc(x) underflows above
const float VX_ERF_XHUGE = 2.9e3;  // erfcx(x) = 1/(√π x) to float precision above
const float VX_ERF_XNEG = -9.382;  // erfcx(x) overflows below
const float VX_FLT_MAX = 3.40282347e38;

// erf(x)/x for |x| ≤ 0.46875, z = x².
float vx_erf_small_ratio(float z) {
    float num = (((VX_ERF_A[4] * z + VX_ERF_A[0]) * z + VX_ERF_A[1]) * z + VX_ERF_A[2]) * z + VX_ERF_A[3];
    float den = (((z + VX_ERF_B[0]) * z + VX_ERF_B[1]) * z + VX_ERF_B[2]) * z + VX_ERF_B[3];
    return num / den;
}

// erfcx(y) for y > 0.46875.
float vx_erfcx_pos_large(float y) {
    if (y <= 4.0) {
        float num = VX_ERF_C[8] * y;
        float den = y;
        for (int i = 0; i < 7; ++i) {
            num = (num + VX_ERF_C[i]) * y;
            den = (den + VX_ERF_D[i]) * y;
        }
        return (num + VX_ERF_C[7]) / (den + VX_ERF_D[7]);
    } else if (y >= VX_ERF_XHUGE) {
        return VX_FRAC_1_SQRT_PI / y;
    }
    float z = 1.0 / (y * y);
    float num = VX_ERF_P[5] * z;
    float den = z;
    for (int i = 0; i < 4; ++i) {
        num = (num + VX_ERF_P[i]) * z;
        den = (den + VX_ERF_Q[i]) * z;
    }
    float r = z * (num + VX_ERF_P[4]) / (den + VX_ERF_Q[4]);
    return (VX_FRAC_1_SQRT_PI - r) / y;
}

// exp(−y²) with Cody's split of the square.
float vx_exp_neg_sq(float y) {
    float yt = trunc(y * 16.0) / 16.0;
    float del = (y - yt) * (y + yt);
    return exp(-yt * yt) * exp(-del);
}

// exp(+y²) with the same split.
float vx_exp_pos_sq(float y) {
    float yt = trunc(y * 16.0) / 16.0;
    float del = (y - yt) * (y + yt);
    return exp(yt * yt) * exp(del);
}

// The error function.
float vx_erf(float x) {
    float y = abs(x);
    if (y <= VX_ERF_THRESH) {
        return x * vx_erf_small_ratio(y * y);
    }
    float c = (y >= VX_ERF_XBIG) ? 0.0 : vx_erfcx_pos_large(y) * vx_exp_neg_sq(y);
    float r = (0.5 - c) + 0.5;
    return (x < 0.0) ? -r : r;
}

// The complementary error function, relative accuracy in the right tail.
float vx_erfc(float x) {
    float y = abs(x);
    if (y <= VX_ERF_THRESH) {
        return 1.0 - x * vx_erf_small_ratio(y * y);
    }
    float c = (y >= VX_ERF_XBIG) ? 0.0 : vx_erfcx_pos_large(y) * vx_exp_neg_sq(y);
    return (x < 0.0) ? 2.0 - c : c;
}

// The scaled complementary error function exp(x²)·erfc(x); FLT_MAX below −9.382.
float vx_erfcx(float x) {
    float y = abs(x);
    if (y <= VX_ERF_THRESH) {
        float z = y * y;
        return exp(z) * (1.0 - x * vx_erf_small_ratio(z));
    }
    if (x < VX_ERF_XNEG) {
        return VX_FLT_MAX;
    }
    float r = vx_erfcx_pos_large(y);
    if (x < 0.0) {
        float e = vx_exp_pos_sq(y);
        return (e + e) - r;
    }
    return r;
}

// erfcx(x) = exp(x²)·erfc(x) for x ≥ 0 (componentwise), one formula on all of [0, ∞):
// the Chebyshev fit of Numerical Recipes' erfcc, erfc(x) = t·exp(−x² + P(t)) with
// t = 1/(1 + x/2), whose relative error is below 1.2e-7 everywhere; here the e^{−x²} is
// left out. Mirrored by `voxmix::tf::shader::erfcx2_f32`.
vec2 vx_erfcx2(vec2 x) {
    vec2 t = 1.0 / (1.0 + 0.5 * x);
    vec2 p = -1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 + t * (-0.18628806
             + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277))))))));
    return t * exp(p);
}

#endif // VX_ERF_GLSL
