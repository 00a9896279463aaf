//! The analytic segment integral (f64 and the f32 shader emulation) in every regime, against
//! an independent reference: adaptive Gauss–Kronrod over the segment of
//! exp(−½ q(x(t))) with q and exp in double-double (`voxmix::tf::reference`), break points
//! around the Gaussian's peak. Prints a table of measured maxima per regime.
//!
//! Error measure: relative error where the reference is ≥ 1e-280 (f64) / 1e-30 (f32),
//! absolute below. Bounds are stated per regime as `rel ≤ base + slope·q_min`, q_min the
//! smallest quadratic form on the segment: the exponent −½q is rounded to f64 (f32) like any
//! input, so an error proportional to q is inherent, not a defect of the formula.
#![allow(clippy::unwrap_used)] // tests may unwrap

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::tf::etf::{
    gauss_segment_mean, gauss_segment_mean_with, segment, segment_exact, segment_optical_depth,
    Etf, SegmentMethod, SERIES_KAPPA,
};
use voxmix::tf::quad;
use voxmix::tf::reference::{quad_form_delta_dd, Dd};
use voxmix::tf::shader::{gauss_segment_mean_f32, segment_optical_depth_f32, EtfGpu};

fn dd(x: f64) -> Dd {
    Dd::from_f64(x)
}

/// ∫₀ᴰ τ along the segment, with the integrand in double-double.
fn reference_depth(etf: &Etf, xf: [f64; 2], xb: [f64; 2], d: f64) -> f64 {
    let cov = etf.cov();
    let f = |t: f64| {
        let td = dd(t);
        let dx = (dd(xf[0]) - dd(etf.mean[0])) + td * (dd(xb[0]) - dd(xf[0]));
        let dy = (dd(xf[1]) - dd(etf.mean[1])) + td * (dd(xb[1]) - dd(xf[1]));
        let q = quad_form_delta_dd(cov, dx, dy);
        (-(q * dd(0.5))).exp().to_f64()
    };
    let zf = etf.whiten(xf);
    let zb = etf.whiten(xb);
    let w = [zb[0] - zf[0], zb[1] - zf[1]];
    let s2 = w[0] * w[0] + w[1] * w[1];
    let mut breaks = Vec::new();
    if s2 > 0.0 {
        let t0 = -(zf[0] * w[0] + zf[1] * w[1]) / s2;
        let width = 1.0 / s2.sqrt();
        for k in [
            -32.0, -16.0, -8.0, -4.0, -2.0, -1.0, 0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0,
        ] {
            breaks.push(t0 + k * width);
        }
    }
    // Geometric breaks towards both ends: where the peak lies outside the segment, the mass
    // sits in a boundary layer of width 1/(u·s) that the peak-centred breaks do not resolve.
    for k in 1..=14 {
        let t = 10f64.powi(-k);
        breaks.extend([t, 1.0 - t]);
    }
    let m = quad::integrate(f, 0.0, 1.0, &breaks, 1e-15, 0.0, 20_000).value;
    etf.opacity * d * m
}

/// Cholesky factor L of [xx, xy, yy] as [l00, l10, l11].
fn chol(c: [f64; 3]) -> [f64; 3] {
    let l00 = c[0].sqrt();
    let l10 = c[1] / l00;
    [l00, l10, (c[2] - l10 * l10).max(0.0).sqrt()]
}

/// x = μ + L z: a feature point with whitened coordinates z.
fn from_whitened(etf: &Etf, z: [f64; 2]) -> [f64; 2] {
    let l = chol(etf.cov());
    [
        etf.mean[0] + l[0] * z[0],
        etf.mean[1] + l[1] * z[0] + l[2] * z[1],
    ]
}

/// A random ETF with major standard deviation `sigma`, condition `cond`, random rotation.
fn random_etf(rng: &mut ChaCha8Rng, sigma: f64, cond: f64, opacity: f64) -> Etf {
    let th: f64 = rng.random_range(0.0..std::f64::consts::PI);
    let (s, c) = th.sin_cos();
    let l1 = sigma * sigma;
    let l2 = l1 / cond;
    let cov = [
        c * c * l1 + s * s * l2,
        c * s * (l1 - l2),
        s * s * l1 + c * c * l2,
    ];
    let mean = [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)];
    Etf::new(mean, cov, [1.0, 0.5, 0.25], opacity, true).expect("valid random ETF")
}

fn log_uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    10f64.powf(rng.random_range(lo..hi))
}

fn unit_dir(rng: &mut ChaCha8Rng) -> [f64; 2] {
    let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    [a.cos(), a.sin()]
}

/// One test case: ETF, segment ends, length.
struct Case {
    etf: Etf,
    xf: [f64; 2],
    xb: [f64; 2],
    d: f64,
}

/// A segment given in whitened coordinates: along direction `dir` from u0 to u1 at
/// perpendicular offset h.
fn whitened_segment(
    rng: &mut ChaCha8Rng,
    etf: &Etf,
    u0: f64,
    u1: f64,
    h: f64,
) -> ([f64; 2], [f64; 2]) {
    let e = unit_dir(rng);
    let n = [-e[1], e[0]];
    let zf = [u0 * e[0] + h * n[0], u0 * e[1] + h * n[1]];
    let zb = [u1 * e[0] + h * n[0], u1 * e[1] + h * n[1]];
    (from_whitened(etf, zf), from_whitened(etf, zb))
}

/// Regime generators: name, case count, (base, slope) of the f64 bound, same for f32.
type Gen = fn(&mut ChaCha8Rng) -> Case;

fn regimes() -> Vec<(&'static str, Gen)> {
    vec![
        ("generic", |r| {
            let etf = {
                let p = (
                    log_uniform(r, -2.0, -0.5),
                    log_uniform(r, 0.0, 2.0),
                    log_uniform(r, -2.0, 2.0),
                );
                random_etf(r, p.0, p.1, p.2)
            };
            let xf = [r.random_range(0.0..1.0), r.random_range(0.0..1.0)];
            let xb = [r.random_range(0.0..1.0), r.random_range(0.0..1.0)];
            Case {
                etf,
                xf,
                xb,
                d: log_uniform(r, -2.0, 1.0),
            }
        }),
        ("constant A=0", |r| {
            let etf = {
                let p = (0.1, log_uniform(r, 0.0, 2.0), 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let z = [r.random_range(-6.0..6.0), r.random_range(-6.0..6.0)];
            let x = from_whitened(&etf, z);
            Case {
                etf,
                xf: x,
                xb: x,
                d: log_uniform(r, -2.0, 1.0),
            }
        }),
        ("A->0 (s 1e-14..1e-2)", |r| {
            let etf = {
                let p = (0.1, log_uniform(r, 0.0, 2.0), 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let zf = [r.random_range(-6.0..6.0), r.random_range(-6.0..6.0)];
            let e = unit_dir(r);
            let s = log_uniform(r, -14.0, -2.0);
            let zb = [zf[0] + s * e[0], zf[1] + s * e[1]];
            Case {
                xf: from_whitened(&etf, zf),
                xb: from_whitened(&etf, zb),
                etf,
                d: 1.0,
            }
        }),
        ("series switch band", |r| {
            let etf = {
                let p = (0.1, log_uniform(r, 0.0, 2.0), 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let um: f64 = r.random_range(-20.0..20.0);
            let s = SERIES_KAPPA * r.random_range(0.5..2.0) / (1.0 + um.abs());
            let h = r.random_range(0.0..3.0);
            let (xf, xb) = whitened_segment(r, &etf, um - 0.5 * s, um + 0.5 * s, h);
            Case {
                etf,
                xf,
                xb,
                d: 1.0,
            }
        }),
        ("same far tail (u0 3..35)", |r| {
            let etf = {
                let p = (0.05, log_uniform(r, 0.0, 2.0), 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let u0 = r.random_range(3.0..35.0);
            let s = log_uniform(r, -1.0, 2.0);
            let h = r.random_range(0.0..3.0);
            let sign = if r.random_bool(0.5) { 1.0 } else { -1.0 };
            let (a, b) = if sign > 0.0 {
                (u0, u0 + s)
            } else {
                (-u0 - s, -u0)
            };
            let (xf, xb) = whitened_segment(r, &etf, a, b, h);
            Case {
                etf,
                xf,
                xb,
                d: 1.0,
            }
        }),
        ("grazing the centre", |r| {
            let etf = {
                let p = (0.05, log_uniform(r, 0.0, 3.0), 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let h = log_uniform(r, -12.0, -3.0);
            let (a, b) = (-r.random_range(0.1..50.0), r.random_range(0.1..50.0));
            let (xf, xb) = whitened_segment(r, &etf, a, b, h);
            Case {
                etf,
                xf,
                xb,
                d: 1.0,
            }
        }),
        ("narrow sigma 1e-6..1e-4", |r| {
            let etf = {
                let p = (log_uniform(r, -6.0, -4.0), log_uniform(r, 0.0, 1.0), 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let zf = [r.random_range(-20.0..20.0), r.random_range(-20.0..20.0)];
            let zb = [r.random_range(-20.0..20.0), r.random_range(-20.0..20.0)];
            let d = log_uniform(r, -2.0, 1.0);
            Case {
                xf: from_whitened(&etf, zf),
                xb: from_whitened(&etf, zb),
                etf,
                d,
            }
        }),
        ("wide sigma 1e2..1e3", |r| {
            let etf = {
                let p = (log_uniform(r, 2.0, 3.0), log_uniform(r, 0.0, 2.0), 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let xf = [r.random_range(0.0..1.0), r.random_range(0.0..1.0)];
            let xb = [r.random_range(0.0..1.0), r.random_range(0.0..1.0)];
            Case {
                etf,
                xf,
                xb,
                d: log_uniform(r, -2.0, 1.0),
            }
        }),
        ("long s 1e2..1e4", |r| {
            let etf = {
                let p = (0.01, log_uniform(r, 0.0, 2.0), 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let s = log_uniform(r, 2.0, 4.0);
            let a = -r.random_range(-0.2..1.2) * s;
            let h = r.random_range(0.0..4.0);
            let (xf, xb) = whitened_segment(r, &etf, a, a + s, h);
            Case {
                etf,
                xf,
                xb,
                d: log_uniform(r, 0.0, 4.0),
            }
        }),
        ("opacity 1e-12 / 1e6", |r| {
            let op = if r.random_bool(0.5) { 1e-12 } else { 1e6 };
            let etf = {
                let p = (0.1, log_uniform(r, 0.0, 2.0), op);
                random_etf(r, p.0, p.1, p.2)
            };
            let zf = [r.random_range(-8.0..8.0), r.random_range(-8.0..8.0)];
            let zb = [r.random_range(-8.0..8.0), r.random_range(-8.0..8.0)];
            let d = log_uniform(r, -3.0, 2.0);
            Case {
                xf: from_whitened(&etf, zf),
                xb: from_whitened(&etf, zb),
                etf,
                d,
            }
        }),
        ("near singular cond 1e8", |r| {
            let etf = {
                let p = (log_uniform(r, -2.0, -1.0), 1e8, 1.0);
                random_etf(r, p.0, p.1, p.2)
            };
            let zf = [r.random_range(-8.0..8.0), r.random_range(-8.0..8.0)];
            let zb = [r.random_range(-8.0..8.0), r.random_range(-8.0..8.0)];
            Case {
                xf: from_whitened(&etf, zf),
                xb: from_whitened(&etf, zb),
                etf,
                d: 1.0,
            }
        }),
    ]
}

/// Smallest quadratic form on the segment (f64, from the whitened ends).
fn q_min(etf: &Etf, xf: [f64; 2], xb: [f64; 2]) -> f64 {
    let zf = etf.whiten(xf);
    let zb = etf.whiten(xb);
    let w = [zb[0] - zf[0], zb[1] - zf[1]];
    let s2 = w[0] * w[0] + w[1] * w[1];
    let t = if s2 > 0.0 {
        (-(zf[0] * w[0] + zf[1] * w[1]) / s2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let z = [zf[0] + t * w[0], zf[1] + t * w[1]];
    z[0] * z[0] + z[1] * z[1]
}

#[test]
fn f64_segment_integral_sweep() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5e6);
    println!(
        "{:<28} {:>5} {:>10} {:>10} {:>9}",
        "f64 regime", "n", "max rel", "max abs*", "max q_min"
    );
    let mut worst_norm = 0.0f64;
    for (name, gen) in regimes() {
        let n = 250;
        let (mut max_rel, mut max_abs, mut max_q) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..n {
            let c = gen(&mut rng);
            let got = segment_optical_depth(&c.etf, c.xf, c.xb, c.d);
            assert!(got.is_finite() && got >= 0.0, "{name}: R = {got}");
            let want = reference_depth(&c.etf, c.xf, c.xb, c.d);
            let qm = q_min(&c.etf, c.xf, c.xb);
            if want >= 1e-280 {
                let rel = ((got - want) / want).abs();
                max_rel = max_rel.max(rel);
                max_q = max_q.max(qm);
                // Stated bound (cond ≤ 1e3): rel ≤ 2e-14 + 1e-15·q_min + 4e-16·z_max·(1 + √q_min),
                // z_max the larger whitened end radius: rounding x to f64 moves z by ε·z_max,
                // which moves q by 2√q·ε·z_max. The near-singular regime is bounded separately.
                let zf = c.etf.whiten(c.xf);
                let zb = c.etf.whiten(c.xb);
                let z_max = zf[0].hypot(zf[1]).max(zb[0].hypot(zb[1]));
                let norm = rel / (2e-14 + 1e-15 * qm + 4e-16 * z_max * (1.0 + qm.sqrt()));
                if !name.starts_with("near singular") {
                    worst_norm = worst_norm.max(norm);
                    assert!(
                        norm <= 1.0,
                        "{name}: rel {rel:e} at q_min {qm}, R {got:e} vs {want:e}"
                    );
                } else {
                    // Σ's condition 1e8 amplifies rounding of x − μ in the minor direction.
                    assert!(
                        rel <= 1e-9 * (1.0 + qm),
                        "{name}: rel {rel:e} at q_min {qm}"
                    );
                }
            } else {
                max_abs = max_abs.max((got - want).abs());
                assert!((got - want).abs() <= 1e-280, "{name}: {got:e} vs {want:e}");
            }
        }
        println!("{name:<28} {n:>5} {max_rel:>10.2e} {max_abs:>10.2e} {max_q:>9.1}");
    }
    println!("worst rel / bound = {worst_norm:.3}");
}

#[test]
fn f32_emulated_shader_sweep() {
    // Reference: the f64 formula (validated above) on exactly the f32 inputs the shader
    // sees, so parameter rounding is excluded and only the f32 arithmetic is measured.
    let mut rng = ChaCha8Rng::seed_from_u64(0xf32);
    println!(
        "{:<28} {:>5} {:>10} {:>10} {:>9}",
        "f32 regime", "n", "max rel", "max abs*", "max q_min"
    );
    for (name, gen) in regimes() {
        let n = 2000;
        let (mut max_rel, mut max_abs, mut max_q) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..n {
            let c = gen(&mut rng);
            let g = EtfGpu::from_etf(&c.etf);
            let xf = c.xf.map(|v| v as f32);
            let xb = c.xb.map(|v| v as f32);
            let d = c.d as f32;
            let got = f64::from(segment_optical_depth_f32(&g, xf, xb, d));
            assert!(got.is_finite() && got >= 0.0, "{name}: R = {got}");
            let wz = |x: [f32; 2]| {
                let dx = f64::from(x[0]) - f64::from(g.mean[0]);
                let dy = f64::from(x[1]) - f64::from(g.mean[1]);
                [
                    f64::from(g.whiten_xx) * dx,
                    f64::from(g.whiten_yx) * dx + f64::from(g.whiten_yy) * dy,
                ]
            };
            let (zf, zb) = (wz(xf), wz(xb));
            let want = f64::from(g.opacity) * f64::from(d) * gauss_segment_mean(zf, zb);
            let w = [zb[0] - zf[0], zb[1] - zf[1]];
            let s2 = w[0] * w[0] + w[1] * w[1];
            let t = if s2 > 0.0 {
                (-(zf[0] * w[0] + zf[1] * w[1]) / s2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let qm = (zf[0] + t * w[0]).powi(2) + (zf[1] + t * w[1]).powi(2);
            // Rounding amplification of the whitening: |W|·|x − μ| over the whitened size.
            let raw = (f64::from(g.whiten_yx).abs() + f64::from(g.whiten_yy).abs())
                * (f64::from(xf[0]) - f64::from(g.mean[0]))
                    .abs()
                    .max((f64::from(xf[1]) - f64::from(g.mean[1])).abs())
                    .max(
                        (f64::from(xb[0]) - f64::from(g.mean[0]))
                            .abs()
                            .max((f64::from(xb[1]) - f64::from(g.mean[1])).abs()),
                    );
            if want >= 1e-30 {
                let rel = ((got - want) / want).abs();
                max_rel = max_rel.max(rel);
                max_q = max_q.max(qm);
                // Stated bound: rel ≤ 2e-6 + 3e-7·q_min + 1.2e-7·raw·√q_min (the last term is
                // the f32 cancellation in z₁ = W₁₀dx + W₁₁dy, large only for ill-conditioned Σ).
                let bound = 2e-6 + 3e-7 * qm + 1.2e-7 * raw * qm.sqrt().max(1.0);
                assert!(
                    rel <= bound,
                    "{name}: rel {rel:e} > {bound:e} (q_min {qm}, raw {raw:e})"
                );
            } else {
                max_abs = max_abs.max((got - want).abs());
                assert!((got - want).abs() <= 1e-30, "{name}: {got:e} vs {want:e}");
            }
        }
        println!("{name:<28} {n:>5} {max_rel:>10.2e} {max_abs:>10.2e} {max_q:>9.1}");
    }
}

#[test]
fn f32_and_f64_match_on_whitened_inputs_across_branches() {
    // Directly on whitened coordinates (no parameter rounding at all).
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut max_rel = 0.0f64;
    for _ in 0..20_000 {
        let zf = [
            rng.random_range(-12.0f32..12.0),
            rng.random_range(-12.0f32..12.0),
        ];
        let e = unit_dir(&mut rng);
        let s = log_uniform(&mut rng, -8.0, 1.5) as f32;
        let zb = [zf[0] + s * e[0] as f32, zf[1] + s * e[1] as f32];
        let got = f64::from(gauss_segment_mean_f32(zf, zb));
        let want = gauss_segment_mean(zf.map(f64::from), zb.map(f64::from));
        if want > 1e-30 {
            let qm = f64::from(zf[0] * zf[0] + zf[1] * zf[1])
                .min(f64::from(zb[0] * zb[0] + zb[1] * zb[1]));
            max_rel = max_rel.max(((got - want) / want).abs() / (1.0 + qm));
        }
    }
    println!("f32 whitened: max rel/(1+q) = {max_rel:.2e}");
    assert!(max_rel < 1e-6, "{max_rel:e}");
}

#[test]
fn series_and_closed_form_agree_at_the_switch() {
    // Both branches forced on the same segments in the overlap band around κ: they must
    // agree to ~1e-15, so the switch is not a jump.
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut max_rel = 0.0f64;
    for _ in 0..5000 {
        let um: f64 = rng.random_range(-30.0..30.0);
        let s = SERIES_KAPPA * rng.random_range(0.9..1.1) / (1.0 + um.abs());
        let h: f64 = rng.random_range(0.0..2.0);
        let e = unit_dir(&mut rng);
        let n = [-e[1], e[0]];
        let z = |u: f64| [u * e[0] + h * n[0], u * e[1] + h * n[1]];
        let (zf, zb) = (z(um - 0.5 * s), z(um + 0.5 * s));
        let a = gauss_segment_mean_with(zf, zb, SegmentMethod::Series);
        let b = gauss_segment_mean_with(zf, zb, SegmentMethod::Closed);
        if b > 1e-280 {
            max_rel = max_rel.max(((a - b) / b).abs() / (1.0 + 0.5 * um * um));
        }
    }
    println!("series vs closed at κ: max rel/(1+u²/2) {max_rel:.2e}");
    assert!(max_rel < 2e-15, "{max_rel:e}");
}

#[test]
fn continuity_in_segment_length_through_zero() {
    // A = 0 exactly must give α·D·exp(−½C), and tiny s must approach it smoothly
    // (relative change O(s²)), from both series and the automatic choice.
    let etf = Etf::new([0.4, 0.3], [0.01, 0.002, 0.02], [1.0; 3], 2.0, true).unwrap();
    let x = [0.45, 0.36];
    let r0 = segment_optical_depth(&etf, x, x, 0.7);
    let exact = 2.0 * 0.7 * (-0.5 * etf.quad_form(x)).exp();
    assert!((r0 / exact - 1.0).abs() < 1e-15, "{r0} vs {exact}");
    let mut prev = r0;
    for k in 1..=30 {
        let eps = 10f64.powi(-k / 2);
        let xb = [x[0] + eps * 0.01, x[1] - eps * 0.02];
        let mid = [(x[0] + xb[0]) / 2.0, (x[1] + xb[1]) / 2.0];
        let r = segment_optical_depth(&etf, x, xb, 0.7);
        let at_mid = 2.0 * 0.7 * (-0.5 * etf.quad_form(mid)).exp();
        let s = {
            let (a, b) = (etf.whiten(x), etf.whiten(xb));
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
        };
        // The series: R = α D exp(−½q_m)(1 + He₂(u_m)s²/24 + …).
        assert!((r / at_mid - 1.0).abs() <= s * s * 0.1 + 1e-15, "k={k}");
        prev = r;
    }
    assert!((prev / r0 - 1.0).abs() < 1e-14);
}

#[test]
fn naive_minimum_can_go_negative_ours_cannot() {
    // Segments through the centre: C − B²/(4A) is 0 exactly; the naive formula with the
    // precision matrix rounds to negative values for some of them, the whitened
    // perpendicular distance never does and R matches the reference.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut negatives = 0;
    for _ in 0..2000 {
        let cond = log_uniform(&mut rng, 0.0, 6.0);
        let etf = random_etf(&mut rng, 0.05, cond, 1.0);
        let v = unit_dir(&mut rng);
        let l = rng.random_range(0.01..0.5);
        let xf = [etf.mean[0] - l * v[0], etf.mean[1] - l * v[1]];
        let xb = [etf.mean[0] + 0.7 * l * v[0], etf.mean[1] + 0.7 * l * v[1]];
        let p = etf.precision();
        let qf = |a: [f64; 2], b: [f64; 2]| {
            p[0] * a[0] * b[0] + p[1] * (a[0] * b[1] + a[1] * b[0]) + p[2] * a[1] * b[1]
        };
        let df = [xf[0] - etf.mean[0], xf[1] - etf.mean[1]];
        let e = [xb[0] - xf[0], xb[1] - xf[1]];
        let (aa, bb, cc) = (qf(e, e), 2.0 * qf(e, df), qf(df, df));
        if cc - bb * bb / (4.0 * aa) < 0.0 {
            negatives += 1;
        }
        let got = segment_optical_depth(&etf, xf, xb, 1.0);
        let want = reference_depth(&etf, xf, xb, 1.0);
        assert!(((got - want) / want).abs() < 1e-12, "{got} vs {want}");
    }
    println!("naive C − B²/4A < 0 in {negatives} of 2000 centre-crossing segments");
    assert!(
        negatives > 0,
        "the hazard this guards against did not show up; widen the test"
    );
}

#[test]
fn segment_colour_approximation_error_order() {
    // Two overlapping ETFs of different colours: the pre-integrated colour is exact for
    // one ETF and O(D³) for the mix. Halving D must cut the error by ≥ 2^2.6.
    let a = Etf::new([0.3, 0.2], [0.01, 0.0, 0.01], [1.0, 0.0, 0.0], 3.0, true).unwrap();
    let b = Etf::new([0.5, 0.25], [0.02, 0.005, 0.01], [0.0, 0.0, 1.0], 2.0, true).unwrap();
    let single = [a.clone()];
    let xf = [0.25, 0.15];
    let dir = [0.35, 0.12];
    let mut errs = Vec::new();
    for k in 0..6 {
        let d = 0.8 / 2f64.powi(k);
        let xb = [xf[0] + d * dir[0], xf[1] + d * dir[1]];
        let ex1 = segment_exact(&single, xf, xb, d, 1e-14);
        let ap1 = segment(&single, xf, xb, d);
        assert!((ex1.emission[0] - ap1.emission[0]).abs() < 1e-13 * ex1.emission[0].max(1e-300));
        let both = [a.clone(), b.clone()];
        let ex = segment_exact(&both, xf, xb, d, 1e-14);
        let ap = segment(&both, xf, xb, d);
        assert_eq!(ex.optical_depth, ap.optical_depth);
        let err = (0..3)
            .map(|c| (ex.emission[c] - ap.emission[c]).abs())
            .fold(0.0, f64::max);
        errs.push(err);
    }
    let orders: Vec<f64> = errs.windows(2).map(|w| (w[0] / w[1]).log2()).collect();
    println!("colour approx errors {errs:?}, orders {orders:.2?}");
    for o in &orders[1..] {
        assert!(*o > 2.6, "order {o}");
    }
}

#[test]
fn invisible_etfs_are_skipped_and_inputs_validated() {
    let mut a = Etf::new([0.3, 0.2], [0.01, 0.0, 0.01], [1.0, 0.0, 0.0], 3.0, true).unwrap();
    let s1 = segment(&[a.clone()], [0.3, 0.2], [0.31, 0.2], 1.0);
    assert!(s1.optical_depth > 0.0);
    a.visible = false;
    let s0 = segment(&[a], [0.3, 0.2], [0.31, 0.2], 1.0);
    assert_eq!(s0.optical_depth, 0.0);
    assert_eq!(s0.emission, [0.0; 3]);
    for (cov, field) in [
        ([0.01, 0.02, 0.01], "covariance"),
        ([-1.0, 0.0, 1.0], "covariance"),
        ([f64::NAN, 0.0, 1.0], "covariance"),
    ] {
        let e = Etf::new([0.0; 2], cov, [1.0; 3], 1.0, true).unwrap_err();
        assert!(e.to_string().contains(field), "{e}");
    }
    assert!(Etf::new([0.0; 2], [1.0, 0.0, 1.0], [1.0; 3], -1.0, true)
        .unwrap_err()
        .to_string()
        .contains("opacity"));
    assert!(
        Etf::new([f64::INFINITY, 0.0], [1.0, 0.0, 1.0], [1.0; 3], 1.0, true)
            .unwrap_err()
            .to_string()
            .contains("mean")
    );
}

#[test]
fn model_components_become_etfs() {
    use voxmix::gmm::model::Component;
    let comp = |cov: [[f64; 2]; 2], visible: bool| Component {
        name: "c".into(),
        weight: 0.5,
        mean: [0.4, 0.2],
        covariance: cov,
        color: [1.0, 0.5, 0.0],
        opacity: 0.5,
        visible,
    };
    let good = comp([[0.01, 0.002], [0.002, 0.02]], false);
    let e = Etf::from_component(&good).unwrap();
    assert_eq!(e.cov(), [0.01, 0.002, 0.02]);
    assert!(!e.visible);
    // Precision times covariance is the identity.
    let (p, c) = (e.precision(), e.cov());
    assert!(
        (p[0] * c[0] + p[1] * c[1] - 1.0).abs() < 1e-14
            && (p[0] * c[1] + p[1] * c[2]).abs() < 1e-14
    );
    let asym = comp([[0.01, 0.002], [0.003, 0.02]], true);
    assert!(Etf::from_component(&asym)
        .unwrap_err()
        .to_string()
        .contains("symmetric"));
}

#[test]
fn etfs_from_model_names_the_bad_component() {
    let json = r#"{"format": "voxmix-model", "version": 1,
      "feature_space": {"axes": ["value", "gradient_magnitude"], "value_range": [0, 1], "gradient_max": 1},
      "components": [
        {"name": "c0", "weight": 0.5, "mean": [0.4, 0.1], "covariance": [[0.004, 0.0007], [0.0007, 0.002]], "color": [0.9, 0.3, 0.2], "opacity": 0.3, "visible": true},
        {"name": "c1", "weight": 0.5, "mean": [0.6, 0.1], "covariance": [[0.004, 0.004], [0.004, 0.004]], "color": [0.9, 0.3, 0.2], "opacity": 0.3}
      ]}"#;
    let mut model: voxmix::gmm::model::Model = serde_json::from_str(json).unwrap();
    let e = voxmix::tf::etfs_from_model(&model).unwrap_err().to_string();
    assert!(
        e.contains("component 1") && e.contains("c1") && e.contains("positive definite"),
        "{e}"
    );
    model.components[1].covariance = [[0.004, 0.0], [0.0, 0.004]];
    let etfs = voxmix::tf::etfs_from_model(&model).unwrap();
    assert_eq!(etfs.len(), 2);
    assert_eq!(etfs[0].mean, [0.4, 0.1]);
}
