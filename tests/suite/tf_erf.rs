//! erf/erfc/erfcx (f64 and the f32 shader emulation) against a double-double reference
//! (`voxmix::tf::reference`: Maclaurin series and Laplace continued fraction, methods
//! independent of Cody's rational approximations). Prints the measured maxima.
#![allow(clippy::unwrap_used)] // tests may unwrap

use voxmix::tf::erf::{erf, erfc, erfcx};
use voxmix::tf::reference::{erf_dd, erfc_dd, erfcx_dd};
use voxmix::tf::shader::{erf_f32, erfc_f32, erfcx_f32};

/// Dense deterministic grid on [lo, hi] plus the range boundaries ±0.46875, ±4.
fn grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let mut v: Vec<f64> = (0..=n)
        .map(|i| lo + (hi - lo) * i as f64 / n as f64)
        .collect();
    for b in [0.468_75, 4.0] {
        for s in [-1.0, 1.0] {
            let x = s * b;
            if x >= lo && x <= hi {
                v.extend([
                    x,
                    f64::from_bits(x.to_bits() + 1),
                    f64::from_bits(x.to_bits() - 1),
                ]);
            }
        }
    }
    v
}

fn rel(a: f64, b: f64) -> f64 {
    if b == 0.0 {
        a.abs()
    } else {
        ((a - b) / b).abs()
    }
}

#[test]
fn f64_erf_family_matches_double_double() {
    let mut max_erf = 0.0f64;
    let mut max_erfc = 0.0f64;
    let mut max_erfcx = 0.0f64;
    for x in grid(-6.0, 26.5, 6000) {
        let r = erf_dd(x).to_f64();
        max_erf = max_erf.max(rel(erf(x), r));
        let rc = erfc_dd(x).to_f64();
        // Below ~1e-300 the reference itself is subnormal; compare only normal values.
        if rc > 1e-300 {
            max_erfc = max_erfc.max(rel(erfc(x), rc));
        }
        if x * x < 700.0 {
            max_erfcx = max_erfcx.max(rel(erfcx(x), erfcx_dd(x).to_f64()));
        }
    }
    // Large arguments of erfcx, where only the asymptotic branch is used.
    for k in 0..=200 {
        let x = 10f64.powf(1.0 + 7.0 * k as f64 / 200.0);
        let r = voxmix::tf::reference::erfcx_cf_dd(x).to_f64();
        max_erfcx = max_erfcx.max(rel(erfcx(x), r));
    }
    println!("f64: max rel err erf {max_erf:.2e}, erfc {max_erfc:.2e}, erfcx {max_erfcx:.2e}");
    assert!(max_erf < 6e-16, "erf {max_erf:e}");
    assert!(max_erfc < 1e-15, "erfc {max_erfc:e}");
    assert!(max_erfcx < 1e-15, "erfcx {max_erfcx:e}");
}

#[test]
fn f64_erf_family_edge_cases() {
    assert_eq!(erf(0.0), 0.0);
    assert_eq!(erf(40.0), 1.0);
    assert_eq!(erf(-40.0), -1.0);
    assert_eq!(erfc(27.0), 0.0);
    assert_eq!(erfc(-40.0), 2.0);
    assert_eq!(erfcx(-27.0), f64::MAX);
    assert!((erfcx(1e300) * 1e300 / voxmix::tf::erf::FRAC_1_SQRT_PI - 1.0).abs() < 1e-15);
    // Symmetries hold exactly by construction.
    for &x in &[0.1, 0.7, 3.3, 5.5] {
        assert_eq!(erf(-x), -erf(x));
        assert!((erfc(-x) - (2.0 - erfc(x))).abs() < 1e-16);
    }
    // Monotone across the branch boundaries.
    for b in [0.468_75f64, 4.0] {
        let lo = f64::from_bits(b.to_bits() - 1);
        assert!(erf(lo) <= erf(b) && erfc(lo) >= erfc(b) && erfcx(lo) >= erfcx(b));
    }
}

#[test]
fn f32_erf_family_error_bounds() {
    let mut max_erf_abs = 0.0f64;
    let mut max_erfc = 0.0f64;
    let mut max_erfcx = 0.0f64;
    for x in grid(-3.0, 9.0, 6000) {
        let xf = x as f32;
        let x = f64::from(xf); // compare at the f32 argument
        max_erf_abs = max_erf_abs.max((f64::from(erf_f32(xf)) - erf_dd(x).to_f64()).abs());
        let rc = erfc_dd(x).to_f64();
        if rc > 1e-36 {
            max_erfc = max_erfc.max(rel(f64::from(erfc_f32(xf)), rc));
        }
        max_erfcx = max_erfcx.max(rel(f64::from(erfcx_f32(xf)), erfcx_dd(x).to_f64()));
    }
    for k in 0..=200 {
        let xf = 10f32.powf(1.0 + 5.0 * k as f32 / 200.0);
        let r = voxmix::tf::reference::erfcx_cf_dd(f64::from(xf)).to_f64();
        max_erfcx = max_erfcx.max(rel(f64::from(erfcx_f32(xf)), r));
    }
    println!(
        "f32 emulation: max abs err erf {max_erf_abs:.2e}, max rel err erfc {max_erfc:.2e}, \
         erfcx {max_erfcx:.2e}"
    );
    assert!(max_erf_abs < 2e-7, "erf {max_erf_abs:e}");
    assert!(max_erfc < 1e-6, "erfc {max_erfc:e}");
    assert!(max_erfcx < 1e-6, "erfcx {max_erfcx:e}");
}

/// The shader's single-formula erfcx (Numerical Recipes' erfcc fit, `vx_erfcx2`), evaluated in
/// f32 as the shader does, against the f64 Cody erfcx: relative error below 4e-7 on [0, 1e4]
/// (fit error 1.2e-7 plus f32 rounding of the polynomial and the exponential).
#[test]
fn shader_erfcx2_matches_f64() {
    let mut worst = 0.0f64;
    let mut x = 0.0f64;
    while x < 1e4 {
        let got = voxmix::tf::shader::erfcx2_f32(x as f32) as f64;
        let want = voxmix::tf::erf::erfcx((x as f32) as f64);
        let rel = (got - want).abs() / want;
        assert!(
            got.is_finite() && rel < 4e-7,
            "x = {x}: {got} vs {want} (rel {rel:.2e})"
        );
        worst = worst.max(rel);
        x = if x < 10.0 { x + 1e-3 } else { x * 1.01 };
    }
    eprintln!("vx_erfcx2 (f32) max relative error {worst:.2e}");
}
