//! The shader side of the ETFs: [`EtfGpu`], the std430 record of `glsl/common/etf.glsl`, and
//! a line-by-line f32 emulation of `glsl/common/erf.glsl` and `etf.glsl`, so that tests can
//! bound the shader's arithmetic error on the CPU against the f64 code of [`super::etf`].
//!
//! # How faithful the emulation is
//! It performs the same f32 operations in the same order as the GLSL. A Vulkan driver may
//! still fuse a·b + c into an fma (SPIR-V without `NoContraction`) and its `exp` is only
//! required to be within (3 + 2|x|) ulp (Vulkan spec, "Precision and Operation of SPIR-V
//! instructions"), whereas Rust's `f32::exp` is within 1 ulp. The bounds that
//! `tests/suite/tf_erf.rs` and `tests/suite/tf_segment.rs` assert therefore hold for the emulation; on a
//! GPU, add the driver's `exp` error (relative ≈ (3 + 2·½q)·6e-8 for an exponent −½q, i.e.
//! ≤ 1.1e-5 at q = 174 where f32 underflows anyway).
//!
//! # Algorithm differences from f64
//! Same three branches as [`super::etf`]; the series branch is taken while
//! s·(1 + |u_m|) ≤ 1 ([`SERIES_KAPPA_F32`]) with a fixed [`SERIES_TERMS_F32`] terms (the
//! next is below 2.3e-8 of the first, under f32 resolution), and erf/erfcx use Cody's coefficients rounded to f32 with f32 cut-offs
//! (erfc underflows above 9.194, erfcx returns `f32::MAX` below −9.382).

use super::etf::Etf;

/// One ETF as the shaders read it from a std430 storage buffer (`Etf` in
/// `glsl/common/etf.glsl`). 48 bytes, 16-byte aligned (its `vec3` forces std430 alignment
/// 16); array stride 48.
///
/// | offset | GLSL          | meaning                                             |
/// |--------|---------------|-----------------------------------------------------|
/// | 0      | `vec2 mean`   | μ                                                   |
/// | 8      | `float whiten_xx` | W₀₀ (W = L⁻¹, Σ = LLᵀ; z₀ = W₀₀·dx)              |
/// | 12     | `float whiten_yx` | W₁₀ (z₁ = W₁₀·dx + W₁₁·dy)                       |
/// | 16     | `float whiten_yy` | W₁₁                                             |
/// | 20     | `float opacity`   | peak extinction per unit length; 0 if invisible |
/// | 24     | `float cull_q`    | segments with \|z\|² > cull_q everywhere count 0 |
/// | 28     | `float pad1`      | 0                                               |
/// | 32     | `vec3 color`      | linear RGB                                      |
/// | 44     | `float pad2`      | 0                                               |
#[repr(C, align(16))]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct EtfGpu {
    /// μ.
    pub mean: [f32; 2],
    /// W₀₀.
    pub whiten_xx: f32,
    /// W₁₀.
    pub whiten_yx: f32,
    /// W₁₁.
    pub whiten_yy: f32,
    /// Peak extinction per unit length (0 for an invisible ETF).
    pub opacity: f32,
    /// Squared whitened distance beyond which a segment counts as 0: [`Q_CUTOFF_F32`] (f32
    /// underflow) from [`EtfGpu::from_etf`]; a renderer may lower it within its skip bound
    /// (`render::gpu`). The shader uses min(cull_q, [`Q_CUTOFF_F32`]).
    pub cull_q: f32,
    /// Padding (0).
    pub pad1: f32,
    /// Linear RGB.
    pub color: [f32; 3],
    /// Padding (0).
    pub pad2: f32,
}

impl EtfGpu {
    /// The record of `etf`, rounded to f32; an invisible ETF gets opacity 0 (renderers may
    /// also leave invisible ETFs out of the buffer altogether).
    pub fn from_etf(etf: &Etf) -> Self {
        let w = etf.whitening();
        Self {
            mean: [etf.mean[0] as f32, etf.mean[1] as f32],
            whiten_xx: w[0] as f32,
            whiten_yx: w[1] as f32,
            whiten_yy: w[2] as f32,
            opacity: if etf.visible { etf.opacity as f32 } else { 0.0 },
            cull_q: Q_CUTOFF_F32,
            pad1: 0.0,
            color: etf.color.map(|c| c as f32),
            pad2: 0.0,
        }
    }

    /// The visible ETFs of a list, in order, as GPU records.
    pub fn visible(etfs: &[Etf]) -> Vec<Self> {
        etfs.iter()
            .filter(|e| e.visible)
            .map(Self::from_etf)
            .collect()
    }
}

// Cody's coefficients, the f64 tables rounded to f32 at use (constant-folded). The GLSL
// literals are checked against these by `glsl_coefficients_match` below.
use super::erf::cody::{A as A64, B as B64, C as C64, D as D64, P as P64, Q as Q64};

macro_rules! f32_table {
    ($name:ident, $src:ident, $n:expr) => {
        #[allow(clippy::cast_possible_truncation)]
        fn $name() -> [f32; $n] {
            $src.map(|v| v as f32)
        }
    };
}
f32_table!(a_tab, A64, 5);
f32_table!(b_tab, B64, 4);
f32_table!(c_tab, C64, 9);
f32_table!(d_tab, D64, 8);
f32_table!(p_tab, P64, 6);
f32_table!(q_tab, Q64, 5);

const FRAC_1_SQRT_PI: f32 = 0.564_189_6;
const THRESH: f32 = 0.468_75;
const XBIG: f32 = 9.194;
const XHUGE: f32 = 2.9e3;
const XNEG: f32 = -9.382;

/// Series branch while s·(1 + |u_m|) ≤ this (f32 variant).
pub const SERIES_KAPPA_F32: f32 = 1.0;
/// Whitened radius above which the Gaussian is treated as 0 in f32.
const Z_HUGE: f32 = 1e18;

#[allow(non_snake_case)]
fn small_ratio(z: f32) -> f32 {
    let (A, B) = (a_tab(), b_tab());
    let num = (((A[4] * z + A[0]) * z + A[1]) * z + A[2]) * z + A[3];
    let den = (((z + B[0]) * z + B[1]) * z + B[2]) * z + B[3];
    num / den
}

#[allow(non_snake_case)]
fn erfcx_pos_large(y: f32) -> f32 {
    let (C, D, P, Q) = (c_tab(), d_tab(), p_tab(), q_tab());
    if y <= 4.0 {
        let mut num = C[8] * y;
        let mut den = y;
        for i in 0..7 {
            num = (num + C[i]) * y;
            den = (den + D[i]) * y;
        }
        (num + C[7]) / (den + D[7])
    } else if y >= XHUGE {
        FRAC_1_SQRT_PI / y
    } else {
        let z = 1.0 / (y * y);
        let mut num = P[5] * z;
        let mut den = z;
        for i in 0..4 {
            num = (num + P[i]) * z;
            den = (den + Q[i]) * z;
        }
        let r = z * (num + P[4]) / (den + Q[4]);
        (FRAC_1_SQRT_PI - r) / y
    }
}

fn exp_neg_sq(y: f32) -> f32 {
    let yt = (y * 16.0).trunc() / 16.0;
    let del = (y - yt) * (y + yt);
    (-yt * yt).exp() * (-del).exp()
}

fn exp_pos_sq(y: f32) -> f32 {
    let yt = (y * 16.0).trunc() / 16.0;
    let del = (y - yt) * (y + yt);
    (yt * yt).exp() * del.exp()
}

/// `vx_erf` of `erf.glsl`, in f32.
pub fn erf_f32(x: f32) -> f32 {
    let y = x.abs();
    if y <= THRESH {
        return x * small_ratio(y * y);
    }
    let c = if y >= XBIG {
        0.0
    } else {
        erfcx_pos_large(y) * exp_neg_sq(y)
    };
    let r = (0.5 - c) + 0.5;
    if x < 0.0 {
        -r
    } else {
        r
    }
}

/// `vx_erfc` of `erf.glsl`, in f32.
pub fn erfc_f32(x: f32) -> f32 {
    let y = x.abs();
    if y <= THRESH {
        return 1.0 - x * small_ratio(y * y);
    }
    let c = if y >= XBIG {
        0.0
    } else {
        erfcx_pos_large(y) * exp_neg_sq(y)
    };
    if x < 0.0 {
        2.0 - c
    } else {
        c
    }
}

/// `vx_erfcx` of `erf.glsl`, in f32.
pub fn erfcx_f32(x: f32) -> f32 {
    let y = x.abs();
    if y <= THRESH {
        let z = y * y;
        return z.exp() * (1.0 - x * small_ratio(z));
    }
    if x < XNEG {
        return f32::MAX;
    }
    let r = erfcx_pos_large(y);
    if x < 0.0 {
        let e = exp_pos_sq(y);
        (e + e) - r
    } else {
        r
    }
}

/// Series terms of the float series branch (etf.glsl `VX_ETF_SERIES_TERMS`).
pub const SERIES_TERMS_F32: i32 = 4;

/// Squared whitened distance beyond which a segment contributes 0 (etf.glsl `VX_ETF_Q_CUTOFF`).
pub const Q_CUTOFF_F32: f32 = 175.0;

/// `etf_gauss_segment_mean` of `etf.glsl`: M(z_f, z_b) in f32.
pub fn gauss_segment_mean_f32(zf: [f32; 2], zb: [f32; 2]) -> f32 {
    gauss_segment_mean_cut_f32(zf, zb, Q_CUTOFF_F32)
}

/// `etf_gauss_segment_mean_cut` of `etf.glsl`: M(z_f, z_b) in f32, 0 where |z|² > `q_cut` on
/// the whole segment.
pub fn gauss_segment_mean_cut_f32(zf: [f32; 2], zb: [f32; 2], q_cut: f32) -> f32 {
    let all = [zf[0], zf[1], zb[0], zb[1]];
    if !all.iter().all(|v| v.abs() < Z_HUGE) {
        // Also catches NaN (comparison false).
        return 0.0;
    }
    let w = [zb[0] - zf[0], zb[1] - zf[1]];
    let s = (w[0] * w[0] + w[1] * w[1]).sqrt();
    let zm = [0.5 * (zf[0] + zb[0]), 0.5 * (zf[1] + zb[1])];
    let qm = zm[0] * zm[0] + zm[1] * zm[1];
    if s == 0.0 {
        return (-0.5 * qm).exp();
    }
    let dir = [w[0] / s, w[1] / s];
    let um = zm[0] * dir[0] + zm[1] * dir[1];
    // Mirrors etf.glsl's far-segment cut-off (integrand underflows f32 on the whole segment).
    let c0 = zf[0] * dir[0] + zf[1] * dir[1];
    let c1 = zb[0] * dir[0] + zb[1] * dir[1];
    let cp = zm[0] * dir[1] - zm[1] * dir[0];
    let cu = if c0 > 0.0 {
        c0
    } else if c1 < 0.0 {
        c1
    } else {
        0.0
    };
    if cp * cp + cu * cu > q_cut {
        return 0.0;
    }
    if s * (1.0 + um.abs()) <= SERIES_KAPPA_F32 {
        let h = 0.5 * s;
        let a = h * um;
        let b = h * h;
        let mut g_prev = 1.0f32;
        let mut g = a;
        let mut sum = 1.0f32;
        let mut inv_fact = 1.0f32;
        for k in 1..=SERIES_TERMS_F32 {
            let n = (2 * k - 1) as f32;
            let g_even = a * g - n * b * g_prev;
            let g_odd = a * g_even - (n + 1.0) * b * g;
            inv_fact /= ((2 * k) * (2 * k + 1)) as f32;
            sum += g_even * inv_fact;
            g_prev = g_even;
            g = g_odd;
        }
        return (-0.5 * qm).exp() * sum.max(0.0);
    }
    let u0 = zf[0] * dir[0] + zf[1] * dir[1];
    let u1 = zb[0] * dir[0] + zb[1] * dir[1];
    let h = 0.5 * ((zf[0] * dir[1] - zf[1] * dir[0]) + (zb[0] * dir[1] - zb[1] * dir[0]));
    let h2 = h * h;
    const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
    let same_tail = u0 >= 0.0 || u1 <= 0.0;
    let near = if u0 >= 0.0 { u0 } else { -u1 };
    let ab = if same_tail {
        [
            near * FRAC_1_SQRT_2,
            (if u0 >= 0.0 { u1 } else { -u0 }) * FRAC_1_SQRT_2,
        ]
    } else {
        [u1 * FRAC_1_SQRT_2, -u0 * FRAC_1_SQRT_2]
    };
    let ex = [erfcx2_f32(ab[0]), erfcx2_f32(ab[1])];
    let integral = if same_tail {
        let delta = (ab[1] - ab[0]) * (ab[1] + ab[0]);
        let bracket = (ex[0] - (-delta).exp() * ex[1]).max(0.0);
        (-0.5 * (h2 + near * near)).exp() * bracket
    } else {
        let e0 = 1.0 - ex[0] * (-ab[0] * ab[0]).exp();
        let e1 = 1.0 - ex[1] * (-ab[1] * ab[1]).exp();
        (-0.5 * h2).exp() * (e0 + e1)
    };
    const SQRT_FRAC_PI_2: f32 = 1.253_314_1;
    (SQRT_FRAC_PI_2 * integral / s).min(1.0)
}

/// One component of `vx_erfcx2` of `erf.glsl`: erfcx(x) for x ≥ 0 from Numerical Recipes'
/// erfcc Chebyshev fit (relative error < 1.2e-7), evaluated in f32 as the shader does.
// The coefficients are quoted as published (and as in erf.glsl); f32 rounds them identically.
#[allow(clippy::excessive_precision)]
pub fn erfcx2_f32(x: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * x);
    let p = -1.265_512_2
        + t * (1.000_023_7
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    t * p.exp()
}

/// `etf_whiten` of `etf.glsl`.
pub fn whiten_f32(e: &EtfGpu, x: [f32; 2]) -> [f32; 2] {
    let dx = x[0] - e.mean[0];
    let dy = x[1] - e.mean[1];
    [e.whiten_xx * dx, e.whiten_yx * dx + e.whiten_yy * dy]
}

/// `etf_segment_optical_depth` of `etf.glsl`.
pub fn segment_optical_depth_f32(e: &EtfGpu, xf: [f32; 2], xb: [f32; 2], d: f32) -> f32 {
    if d.is_nan() || d <= 0.0 || e.opacity == 0.0 {
        return 0.0;
    }
    e.opacity * d * gauss_segment_mean_f32(whiten_f32(e, xf), whiten_f32(e, xb))
}

/// `etf_extinction` of `etf.glsl`: τ(x).
pub fn extinction_f32(e: &EtfGpu, x: [f32; 2]) -> f32 {
    let z = whiten_f32(e, x);
    e.opacity * (-0.5 * (z[0] * z[0] + z[1] * z[1])).exp()
}

/// `vx_one_minus_exp_neg_over` of `etf.glsl`: (1 − e^{−r})/r without cancellation for
/// small r. GLSL has no expm1, and 1 − exp(−r) loses log10(1/r) digits to the rounding of a
/// device `exp` (whose error bound is several ulp), so below r = 0.5 the Taylor
/// series Σ (−r)ᵏ/(k+1)! to k = 8 is used (truncation < 6e-10 relative there); above, 1 −
/// e^{−r} ≥ 0.39 and nothing cancels.
pub fn one_minus_exp_neg_over_f32(r: f32) -> f32 {
    if r < 0.5 {
        1.0 - r
            * (1.0 / 2.0
                - r * (1.0 / 6.0
                    - r * (1.0 / 24.0
                        - r * (1.0 / 120.0
                            - r * (1.0 / 720.0
                                - r * (1.0 / 5040.0
                                    - r * (1.0 / 40320.0 - r * (1.0 / 362880.0))))))))
    } else {
        (1.0 - (-r).exp()) / r
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    #[test]
    fn std430_layout() {
        assert_eq!(size_of::<EtfGpu>(), 48);
        assert_eq!(align_of::<EtfGpu>(), 16);
        assert_eq!(offset_of!(EtfGpu, mean), 0);
        assert_eq!(offset_of!(EtfGpu, whiten_xx), 8);
        assert_eq!(offset_of!(EtfGpu, whiten_yx), 12);
        assert_eq!(offset_of!(EtfGpu, whiten_yy), 16);
        assert_eq!(offset_of!(EtfGpu, opacity), 20);
        assert_eq!(offset_of!(EtfGpu, cull_q), 24);
        assert_eq!(offset_of!(EtfGpu, pad1), 28);
        assert_eq!(offset_of!(EtfGpu, color), 32);
        assert_eq!(offset_of!(EtfGpu, pad2), 44);
    }

    /// Parses `const float NAME[N] = float[](...)` from erf.glsl.
    fn glsl_table(src: &str, name: &str) -> Vec<f32> {
        let key = format!("const float {name}[");
        let start = src
            .find(&key)
            .unwrap_or_else(|| panic!("{name} missing in erf.glsl"));
        let open = start + src[start..].find("float[](").unwrap() + "float[](".len();
        let close = open + src[open..].find(')').unwrap();
        src[open..close]
            .split(',')
            .map(|t| t.trim().parse::<f32>().unwrap())
            .collect()
    }

    #[test]
    fn glsl_coefficients_match() {
        let src = include_str!("../../glsl/common/erf.glsl");
        let tabs: [(&str, Vec<f32>); 6] = [
            ("VX_ERF_A", a_tab().to_vec()),
            ("VX_ERF_B", b_tab().to_vec()),
            ("VX_ERF_C", c_tab().to_vec()),
            ("VX_ERF_D", d_tab().to_vec()),
            ("VX_ERF_P", p_tab().to_vec()),
            ("VX_ERF_Q", q_tab().to_vec()),
        ];
        for (name, want) in tabs {
            assert_eq!(glsl_table(src, name), want, "{name}");
        }
    }

    #[test]
    fn series_one_minus_exp_continuous_at_switch() {
        let below = one_minus_exp_neg_over_f32(0.499_999_97);
        let above = one_minus_exp_neg_over_f32(0.5);
        assert!((below - above).abs() < 3e-7, "{below} vs {above}");
        for k in 0..=1000 {
            let r = k as f32 * 1e-3;
            let exact = if r == 0.0 {
                1.0
            } else {
                -(-f64::from(r)).exp_m1() / f64::from(r)
            };
            let got = f64::from(one_minus_exp_neg_over_f32(r));
            assert!((got / exact - 1.0).abs() < 3e-7, "r={r}: {got} vs {exact}");
        }
    }
}
