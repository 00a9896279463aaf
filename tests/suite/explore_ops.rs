//! The exploration core's ellipse decomposition, ETF operations (with undo) and edit lists.
//!
//! Tolerances: reconstructions are compared relative to ‖Σ‖ (the largest eigenvalue), the
//! scale of the rounding of Σ's entries; a small eigenvalue of a stiff Σ is only determined
//! to ≈ ε·cond relative by those entries, so stiff checks are stated in that unit.
#![allow(clippy::unwrap_used)] // tests may unwrap

use crate::support;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI};
use support::models::{component, mat_norm, mat_rel_diff, model};
use voxmix::explore::edits::{self, Edit, EditError, EditList};
use voxmix::explore::ellipse::{compose, wrap_angle, Ellipse, EllipseError, MAX_CONDITION};
use voxmix::explore::ops::{self, NewComponent, OpError, DEFAULT_SPREAD};
use voxmix::explore::with_names;
use voxmix::features::histogram::Histogram2D;
use voxmix::gmm::model::{Component, Model};
use voxmix::tf::etf::{det_sym2, Etf};

fn three() -> Model {
    model(vec![
        component("", 0.5, [0.2, 0.1], [[0.004, 0.001], [0.001, 0.002]]),
        component("", 0.3, [0.6, 0.3], [[0.001, 0.0], [0.0, 0.001]]),
        component("", 0.2, [0.8, 0.05], [[0.0003, -0.0002], [-0.0002, 0.0009]]),
    ])
}

/// A random SPD covariance: log-uniform scale 1e-6..1, condition 1..10^max_log_cond, any angle.
/// Random covariances of major radius 1e-3 … 1.
fn random_cov(rng: &mut ChaCha8Rng, max_log_cond: f64) -> [[f64; 2]; 2] {
    support::models::random_cov(rng, -3.0..0.0, max_log_cond)
}

fn assert_spd(c: &Component) {
    let m = c.covariance;
    assert_eq!(m[0][1], m[1][0], "exactly symmetric: {m:?}");
    Etf::from_component(c).unwrap_or_else(|e| panic!("{m:?} not accepted as ETF: {e}"));
    let (a, b, d) = (m[0][0], m[0][1], m[1][1]);
    assert!(a > 0.0 && d > 0.0 && det_sym2(a, b, d) > 0.0, "{m:?}");
}

fn assert_valid(m: &Model) {
    for c in &m.components {
        assert_spd(c);
    }
    let sum: f64 = m.components.iter().map(|c| c.weight).sum();
    assert!((sum - 1.0).abs() <= 1e-12, "weights sum to {sum}");
    let mut names: Vec<&str> = m.components.iter().map(|c| c.name.as_str()).collect();
    assert!(names.iter().all(|n| !n.is_empty()));
    names.sort_unstable();
    names.dedup();
    assert_eq!(names.len(), m.components.len(), "names unique");
}

// ---------------------------------------------------------------- ellipse

/// Σ → (radii, angle) → Σ reproduces Σ to 4ε relative to ‖Σ‖ for conditions up to 1e12,
/// and λ₁λ₂ equals det Σ to 1e-13 relative (the small eigenvalue comes from det/λ₁).
#[test]
fn ellipse_round_trip_random_including_stiff() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut worst: f64 = 0.0;
    for _ in 0..20_000 {
        let cov = random_cov(&mut rng, 12.0);
        let e = Ellipse::from_covariance(cov).unwrap();
        assert!(e.radii[0] >= e.radii[1] && e.radii[1] > 0.0);
        assert!(e.angle > -FRAC_PI_2 && e.angle <= FRAC_PI_2);
        let back = e.covariance();
        worst = worst.max(mat_rel_diff(back, cov));
        let det = det_sym2(cov[0][0], cov[0][1], cov[1][1]);
        let prod = (e.radii[0] * e.radii[1]).powi(2);
        assert!(
            (prod - det).abs() <= 1e-13 * det,
            "{cov:?}: {prod} vs {det}"
        );
    }
    assert!(
        worst <= 4.0 * f64::EPSILON,
        "worst reconstruction {worst:e}"
    );
}

/// Axis-aligned stiff matrices have exact entries: radii come out exact (1e-15 relative).
#[test]
fn ellipse_axis_aligned_stiff_is_exact() {
    for k in 0..=12 {
        let small = 10f64.powi(-k);
        for (cov, angle) in [
            ([[1.0, 0.0], [0.0, small]], 0.0),
            ([[small, 0.0], [0.0, 1.0]], FRAC_PI_2),
        ] {
            let e = Ellipse::from_covariance(cov).unwrap();
            if k > 0 {
                assert!((e.angle - angle).abs() <= 1e-15, "{cov:?}: {}", e.angle);
            }
            assert!((e.radii[0] - 1.0).abs() <= 1e-15);
            assert!((e.radii[1] - small.sqrt()).abs() <= 1e-15 * small.sqrt());
        }
    }
}

/// Circles: angle exactly 0; almost-circles (gap 1e-17..1e-9 relative, any orientation): a
/// finite angle in range and reconstruction to 12ε of ‖Σ‖ (snapping costs ≤ 8ε).
#[test]
fn ellipse_nearly_circular_is_stable() {
    let e = Ellipse::from_covariance([[0.003, 0.0], [0.0, 0.003]]).unwrap();
    assert_eq!(e.angle, 0.0);
    assert_eq!(e.radii[0], e.radii[1]);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..5000 {
        let s = 10f64.powf(rng.random_range(-6.0..0.0));
        let gap = 10f64.powf(rng.random_range(-17.0..-9.0));
        let r = s.sqrt();
        let cov = compose([r * (1.0 + gap), r], rng.random_range(-PI..PI));
        let e = Ellipse::from_covariance(cov).unwrap();
        assert!(e.angle.is_finite() && e.angle > -FRAC_PI_2 && e.angle <= FRAC_PI_2);
        assert!(mat_rel_diff(e.covariance(), cov) <= 12.0 * f64::EPSILON);
        let p = Ellipse::from_precision(e.precision()).unwrap();
        assert!(((p.radii[0] - e.radii[0]) / e.radii[0]).abs() <= 1e-14);
    }
}

/// The precision decomposition (eq. 12) gives the same ellipse as the covariance one.
#[test]
fn ellipse_from_precision_matches() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..5000 {
        let cov = random_cov(&mut rng, 6.0);
        let e = Ellipse::from_covariance(cov).unwrap();
        let p = Ellipse::from_precision(e.precision()).unwrap();
        for k in 0..2 {
            assert!(
                ((p.radii[k] - e.radii[k]) / e.radii[k]).abs() <= 1e-9,
                "{e:?} {p:?}"
            );
        }
        if e.radii[0] > e.radii[1] * (1.0 + 1e-6) {
            let da = wrap_angle(p.angle - e.angle).abs();
            assert!(da <= 1e-6, "{e:?} {p:?}");
        }
        // Σ·Σ⁻¹ = I to the conditioning of Σ.
        let (s, q) = (e.covariance(), e.precision());
        for i in 0..2 {
            for j in 0..2 {
                let v = s[i][0] * q[0][j] + s[i][1] * q[1][j];
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((v - want).abs() <= 1e-9, "{s:?}·{q:?}");
            }
        }
    }
}

/// Rebuilding always gives an exactly symmetric SPD matrix accepted by `Etf`, at any angle,
/// with radii spanning 1e-80..1e80 and any ratio (clamped to condition ≤ 1e12).
#[test]
fn ellipse_rebuild_is_always_spd() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..20_000 {
        let r0 = 10f64.powf(rng.random_range(-80.0..80.0));
        let r1 = r0 * 10f64.powf(rng.random_range(-20.0..3.0));
        let cov = compose([r0, r1], rng.random_range(-10.0..10.0));
        let c = component("x", 1.0, [0.0, 0.0], cov);
        assert_spd(&c);
        let e = Ellipse::from_covariance(cov).unwrap();
        let cond = (e.radii[0] / e.radii[1]).powi(2);
        assert!(cond <= MAX_CONDITION * (1.0 + 1e-3), "condition {cond:e}");
    }
}

#[test]
fn ellipse_rejects_bad_input() {
    assert!(matches!(
        Ellipse::from_covariance([[1.0, 0.1], [0.2, 1.0]]),
        Err(EllipseError::NotSymmetric(_))
    ));
    assert!(matches!(
        Ellipse::from_covariance([[f64::NAN, 0.0], [0.0, 1.0]]),
        Err(EllipseError::NotFinite(_))
    ));
    for bad in [
        [[1.0, 1.0], [1.0, 1.0]],
        [[1.0, 2.0], [2.0, 1.0]],
        [[-1.0, 0.0], [0.0, 1.0]],
        [[0.0, 0.0], [0.0, 1.0]],
    ] {
        let e = Ellipse::from_covariance(bad).unwrap_err();
        assert!(matches!(e, EllipseError::NotDefinite(_)), "{bad:?}");
        assert!(e.to_string().contains("regularize"));
    }
}

#[test]
fn wrap_angle_reduces_mod_pi() {
    for (a, want) in [
        (0.0, 0.0),
        (FRAC_PI_2, FRAC_PI_2),
        (-FRAC_PI_2, FRAC_PI_2),
        (PI, 0.0),
        (0.75 * PI, -0.25 * PI),
        (-0.75 * PI, 0.25 * PI),
        (10.0 * PI + 0.1, 0.1),
    ] {
        assert!(
            (wrap_angle(a) - want).abs() <= 1e-12,
            "{a} → {}",
            wrap_angle(a)
        );
    }
}

// ---------------------------------------------------------------- ops

#[test]
fn simple_ops_do_what_they_say_and_undo_exactly() {
    let m = three();
    let named = with_names(&m);
    let (t, u) = ops::translate(&m, "c1", [0.01, -0.02]).unwrap();
    assert_eq!(t.components[1].mean, [0.6 + 0.01, 0.3 - 0.02]);
    assert_eq!(t.components[0], named.components[0]);
    assert_eq!(ops::undo(&t, &u).unwrap(), named);

    let (c, u) = ops::recolor(&m, "c2", [1.0, 0.0, 0.25]).unwrap();
    assert_eq!(c.components[2].color, [1.0, 0.0, 0.25]);
    assert_eq!(ops::undo(&c, &u).unwrap(), named);
    let (o, u) = ops::set_opacity(&m, "c0", 2.5).unwrap();
    assert_eq!(o.components[0].opacity, 2.5);
    assert_eq!(ops::undo(&o, &u).unwrap(), named);
    let (v, u) = ops::set_visibility(&m, "c0", false).unwrap();
    assert!(!v.components[0].visible);
    assert_eq!(ops::undo(&v, &u).unwrap(), named);
}

/// Scaling multiplies the radii along the current axes (1e-13 relative) and keeps the angle.
#[test]
fn scale_multiplies_radii() {
    let m = three();
    let before = Ellipse::from_covariance(m.components[0].covariance).unwrap();
    let (s, u) = ops::scale(&m, "c0", [2.0, 0.5]).unwrap();
    let after = Ellipse::from_covariance(s.components[0].covariance).unwrap();
    assert!((after.radii[0] / before.radii[0] - 2.0).abs() <= 1e-13);
    assert!((after.radii[1] / before.radii[1] - 0.5).abs() <= 1e-13);
    assert!((after.angle - before.angle).abs() <= 1e-13);
    assert_eq!(ops::undo(&s, &u).unwrap(), with_names(&m));
    // Swapping the axes' roles: the old minor axis becomes the major one.
    let (s, _) = ops::scale(&m, "c0", [1.0, 10.0]).unwrap();
    let e = Ellipse::from_covariance(s.components[0].covariance).unwrap();
    assert!((e.radii[0] / before.radii[1] - 10.0).abs() <= 1e-12);
    assert!((wrap_angle(e.angle - before.angle - FRAC_PI_2)).abs() <= 1e-12);
    for bad in [
        [0.0, 1.0],
        [1.0, -2.0],
        [f64::NAN, 1.0],
        [f64::INFINITY, 1.0],
    ] {
        let err = ops::scale(&m, "c0", bad).unwrap_err();
        assert!(
            matches!(
                err,
                OpError::Invalid {
                    field: "factors",
                    ..
                }
            ),
            "{err}"
        );
    }
}

/// Rotation keeps the radii and adds to the angle; by π it is the identity (4ε of ‖Σ‖).
#[test]
fn rotate_adds_angle() {
    let m = three();
    let before = Ellipse::from_covariance(m.components[2].covariance).unwrap();
    let (r, u) = ops::rotate(&m, "c2", 0.3).unwrap();
    let after = Ellipse::from_covariance(r.components[2].covariance).unwrap();
    assert!((wrap_angle(after.angle - before.angle - 0.3)).abs() <= 1e-12);
    for k in 0..2 {
        assert!((after.radii[k] / before.radii[k] - 1.0).abs() <= 1e-13);
    }
    assert_eq!(ops::undo(&r, &u).unwrap(), with_names(&m));
    let (r, _) = ops::rotate(&m, "c2", PI).unwrap();
    assert!(
        mat_rel_diff(r.components[2].covariance, m.components[2].covariance) <= 4.0 * f64::EPSILON
    );
    // A circle is unchanged by any rotation.
    let (r, _) = ops::rotate(&m, "c1", 1.234).unwrap();
    assert!(
        mat_rel_diff(r.components[1].covariance, m.components[1].covariance) <= 4.0 * f64::EPSILON
    );
}

/// 200 random rotations of a condition-1e12 and of an almost circular ellipse: always SPD;
/// the major radius stays to 1e-12, the minor to 200·ε·cond (each rebuild rounds the entries,
/// which moves the small eigenvalue by ≈ ε·λ₁), i.e. 5e-2 at 1e12 and 1e-12 for the circle.
#[test]
fn repeated_rotations_of_extreme_ellipses_stay_spd() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for (cond, tol_minor) in [(1e12, 5e-2), (1e6, 1e-7), (1.0 + 1e-15, 1e-12)] {
        let r0 = 0.05;
        let cov = compose([r0, r0 / f64::sqrt(cond)], 0.4);
        let mut m = model(vec![component("c0", 1.0, [0.5, 0.5], cov)]);
        let e0 = Ellipse::from_covariance(cov).unwrap();
        for _ in 0..200 {
            m = ops::rotate(&m, "c0", rng.random_range(-3.0..3.0))
                .unwrap()
                .0;
            assert_spd(&m.components[0]);
        }
        let e = Ellipse::from_covariance(m.components[0].covariance).unwrap();
        assert!((e.radii[0] / e0.radii[0] - 1.0).abs() <= 1e-12, "{cond:e}");
        assert!(
            (e.radii[1] / e0.radii[1] - 1.0).abs() <= tol_minor,
            "{cond:e}: {e:?} vs {e0:?}"
        );
    }
}

/// The equal-weight mixture of the two children has the parent's mean and covariance to
/// 1e-12 relative (mean error in units of √λ₁, covariance in units of λ₁), for conditions up
/// to 1e10 and spreads 0.05..0.95.
#[test]
fn subdivide_preserves_moments() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut worst: f64 = 0.0;
    for i in 0..5000 {
        let cov = random_cov(&mut rng, 10.0);
        let mean = [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)];
        let spread = if i == 0 {
            DEFAULT_SPREAD
        } else {
            rng.random_range(0.05..0.95)
        };
        let m = model(vec![
            component("c0", 0.6, mean, cov),
            component("c1", 0.4, [0.1, 0.1], [[0.01, 0.0], [0.0, 0.01]]),
        ]);
        let (s, u) = ops::subdivide(&m, "c0", spread).unwrap();
        assert_valid(&s);
        let (a, b) = (&s.components[0], &s.components[1]);
        assert_eq!((a.name.as_str(), b.name.as_str()), ("c0a", "c0b"));
        assert_eq!((a.weight, b.weight), (0.3, 0.3));
        assert_eq!(
            (a.color, a.opacity, a.visible),
            (m.components[0].color, 0.6, true)
        );
        assert_eq!((b.color, b.opacity), (m.components[0].color, 0.6));
        assert_eq!(s.components[2].name, "c1");
        let lam1 = mat_norm(cov);
        let mm = [0.5 * (a.mean[0] + b.mean[0]), 0.5 * (a.mean[1] + b.mean[1])];
        let em = (mm[0] - mean[0]).abs().max((mm[1] - mean[1]).abs()) / lam1.sqrt();
        let mut mix = a.covariance;
        for ch in [a, b] {
            let d = [ch.mean[0] - mm[0], ch.mean[1] - mm[1]];
            for r in 0..2 {
                for c in 0..2 {
                    mix[r][c] += 0.5 * d[r] * d[c];
                }
            }
        }
        worst = worst.max(em).max(mat_rel_diff(mix, cov));
        assert_eq!(ops::undo(&s, &u).unwrap(), m);
    }
    assert!(worst <= 1e-12, "worst moment error {worst:e}");
}

/// Children sit on the major axis (a circle: the x axis) at ±a·r₁.
#[test]
fn subdivide_geometry_and_names() {
    let m = three();
    let (s, _) = ops::subdivide(&m, "c1", 0.5).unwrap();
    let r = 0.001f64.sqrt();
    assert!((s.components[1].mean[0] - (0.6 + 0.5 * r)).abs() <= 1e-15);
    assert!((s.components[2].mean[0] - (0.6 - 0.5 * r)).abs() <= 1e-15);
    assert_eq!(s.components[1].mean[1], 0.3);
    let e = Ellipse::from_covariance(s.components[1].covariance).unwrap();
    // Along x: 0.75·λ₁ < λ₂ = λ₁, so the child's major axis is y now.
    assert!((e.radii[1] - 0.75f64.sqrt() * r).abs() <= 1e-15);
    // A second subdivision of a child, then a name collision resolved with a number.
    let (s2, _) = ops::subdivide(&s, "c1a", 0.5).unwrap();
    let names: Vec<_> = s2.components.iter().map(|c| c.name.clone()).collect();
    assert_eq!(names, ["c0", "c1aa", "c1ab", "c1b", "c2"]);
    let (s3, _) = ops::subdivide(&s2, "c1b", 0.5).unwrap();
    assert_eq!(s3.components[3].name, "c1ba");
    let taken = model(vec![
        component("p", 0.5, [0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]]),
        component("pa", 0.5, [1.0, 0.0], [[1.0, 0.0], [0.0, 1.0]]),
    ]);
    let (t, _) = ops::subdivide(&taken, "p", 0.5).unwrap();
    assert_eq!(t.components[0].name, "pa2");
    assert_eq!(t.components[1].name, "pb");
    for bad in [0.0, 1.0, -0.5, f64::NAN] {
        let e = ops::subdivide(&m, "c1", bad).unwrap_err();
        assert!(matches!(
            e,
            OpError::Invalid {
                field: "spread",
                ..
            }
        ));
    }
}

#[test]
fn remove_renormalizes_and_refuses_the_last() {
    let m = three();
    let (r, u) = ops::remove(&m, "c1").unwrap();
    assert_eq!(r.components.len(), 2);
    assert_eq!(r.components[1].name, "c2");
    assert!((r.components[0].weight - 0.5 / 0.7).abs() <= 1e-15);
    assert!((r.components[1].weight - 0.2 / 0.7).abs() <= 1e-15);
    assert_eq!(ops::undo(&r, &u).unwrap(), with_names(&m));
    let one = model(vec![component(
        "c0",
        1.0,
        [0.0, 0.0],
        [[1.0, 0.0], [0.0, 1.0]],
    )]);
    let e = ops::remove(&one, "c0").unwrap_err();
    assert!(e.to_string().contains("last component"), "{e}");
    let e = ops::remove(&m, "c7").unwrap_err();
    assert_eq!(
        e.to_string(),
        "`component`: no component is named \"c7\"; use one of c0, c1, c2"
    );
}

#[test]
fn insert_weights_names_and_errors() {
    let m = three();
    let new = NewComponent {
        name: None,
        mean: [0.61, 0.31],
        covariance: [[0.0005, 0.0], [0.0, 0.0005]],
        color: [0.0, 1.0, 0.0],
        opacity: None,
        weight: None,
        visible: true,
    };
    let (i, u) = ops::insert(&m, &new).unwrap();
    assert_valid(&i);
    let c = &i.components[3];
    assert_eq!(c.name, "c1u0", "named after the nearest component");
    assert_eq!((c.weight, c.opacity), (0.25, 0.25));
    assert!((i.components[0].weight - 0.375).abs() <= 1e-15);
    assert_eq!(ops::undo(&i, &u).unwrap(), with_names(&m));
    let (i2, _) = ops::insert(&i, &new).unwrap();
    assert_eq!(i2.components[4].name, "c1u1");
    let named = NewComponent {
        name: Some("vessel".into()),
        weight: Some(0.1),
        opacity: Some(3.0),
        ..new.clone()
    };
    let (i3, _) = ops::insert(&m, &named).unwrap();
    assert_eq!(
        (
            i3.components[3].name.as_str(),
            i3.components[3].weight,
            i3.components[3].opacity
        ),
        ("vessel", 0.1, 3.0)
    );
    assert_valid(&i3);
    for (bad, field) in [
        (
            NewComponent {
                name: Some("c0".into()),
                ..new.clone()
            },
            "name",
        ),
        (
            NewComponent {
                name: Some(String::new()),
                ..new.clone()
            },
            "name",
        ),
        (
            NewComponent {
                weight: Some(1.0),
                ..new.clone()
            },
            "weight",
        ),
        (
            NewComponent {
                weight: Some(0.0),
                ..new.clone()
            },
            "weight",
        ),
        (
            NewComponent {
                opacity: Some(-1.0),
                ..new.clone()
            },
            "opacity",
        ),
        (
            NewComponent {
                mean: [f64::NAN, 0.0],
                ..new.clone()
            },
            "mean",
        ),
        (
            NewComponent {
                color: [-0.1, 0.0, 0.0],
                ..new.clone()
            },
            "color",
        ),
        (
            NewComponent {
                covariance: [[1.0, 2.0], [2.0, 1.0]],
                ..new.clone()
            },
            "covariance",
        ),
    ] {
        match ops::insert(&m, &bad) {
            Err(OpError::Invalid { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
    }
}

/// 3000 random operations (including stiff and near-circular components, subdivisions,
/// insertions and removals): after each, every covariance is symmetric positive definite
/// and accepted as an ETF, weights sum to 1 (1e-12), names are unique; undoing everything in
/// reverse order gives back the starting model bit for bit.
#[test]
fn random_sequences_keep_models_valid_and_undo_exactly() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for run in 0..30 {
        let start = model(vec![
            component("c0", 0.4, [0.2, 0.2], compose([0.1, 0.1 * 1e-6], 0.3)),
            component(
                "c1",
                0.3,
                [0.5, 0.1],
                compose([0.02, 0.02 * (1.0 - 1e-15)], -1.0),
            ),
            component("c2", 0.3, [0.7, 0.4], random_cov(&mut rng, 8.0)),
        ]);
        let mut m = start.clone();
        let mut undos = Vec::new();
        for _ in 0..100 {
            let names: Vec<String> = m.components.iter().map(|c| c.name.clone()).collect();
            let name = names[rng.random_range(0..names.len())].clone();
            let r = match rng.random_range(0..9) {
                0 => ops::translate(
                    &m,
                    &name,
                    [rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1)],
                ),
                1 => ops::scale(
                    &m,
                    &name,
                    [
                        10f64.powf(rng.random_range(-3.0..3.0)),
                        10f64.powf(rng.random_range(-3.0..3.0)),
                    ],
                ),
                2 | 3 => ops::rotate(&m, &name, rng.random_range(-4.0..4.0)),
                4 => ops::recolor(&m, &name, [rng.random(), rng.random(), rng.random()]),
                5 => ops::set_opacity(&m, &name, rng.random_range(0.0..5.0)),
                6 if m.components.len() < 12 => {
                    ops::subdivide(&m, &name, rng.random_range(0.05..0.95))
                }
                7 if m.components.len() > 1 => ops::remove(&m, &name),
                _ => ops::insert(
                    &m,
                    &NewComponent {
                        name: None,
                        mean: [rng.random(), rng.random()],
                        covariance: random_cov(&mut rng, 12.0),
                        color: [1.0, 1.0, 1.0],
                        opacity: None,
                        weight: None,
                        visible: rng.random_bool(0.5),
                    },
                ),
            };
            let (next, u) = r.unwrap();
            assert_valid(&next);
            undos.push(u);
            m = next;
        }
        for u in undos.iter().rev() {
            m = ops::undo(&m, u).unwrap();
        }
        assert_eq!(m, start, "run {run}");
    }
}

#[test]
fn undo_out_of_order_is_an_error() {
    let m = three();
    let (a, _ua) = ops::subdivide(&m, "c0", 0.5).unwrap();
    let (_b, ub) = ops::translate(&a, "c0a", [0.1, 0.0]).unwrap();
    let e = ops::undo(&m, &ub).unwrap_err();
    assert!(e.to_string().contains("reverse order"), "{e}");
}

// ---------------------------------------------------------------- edit lists

const EXAMPLE: &str = r#"{"format": "voxmix-edits", "version": 1, "step": 0, "edits": [
  {"op": "translate", "component": "c1", "delta": [0.01, 0.0]},
  {"op": "scale", "component": "c1", "factors": [2.0, 0.5]},
  {"op": "rotate", "component": "c1", "angle_rad": 0.3},
  {"op": "recolor", "component": "c2", "color": [1.0, 0.2, 0.1]},
  {"op": "set_opacity", "component": "c2", "opacity": 0.8},
  {"op": "set_visibility", "component": "c0", "visible": false},
  {"op": "subdivide", "component": "c2", "spread": 0.5},
  {"op": "remove", "component": "c2b"},
  {"op": "insert", "mean": [0.4, 0.1], "covariance": [[0.001, 0.0], [0.0, 0.002]],
   "color": [0.0, 1.0, 0.0], "opacity": 0.5, "weight": 0.1, "name": "vessel", "visible": true}
]}"#;

/// The documented example parses, applies like the chain of ops, and undoes exactly.
#[test]
fn edit_list_example_applies_and_undoes() {
    let list = EditList::from_json(EXAMPLE, "example.json".as_ref()).unwrap();
    assert_eq!(list.edits.len(), 9);
    assert_eq!(list.step, Some(0));
    let m = three();
    let (out, undos) = edits::apply(&m, &list).unwrap();
    assert_valid(&out);
    let names: Vec<_> = out.components.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["c0", "c1", "c2a", "vessel"]);
    assert!(!out.components[0].visible);
    assert_eq!(out.components[2].color, [1.0, 0.2, 0.1]);
    let mut chain = m.clone();
    for e in &list.edits {
        chain = e.apply(&chain).unwrap().0;
    }
    assert_eq!(chain, out);
    assert_eq!(edits::undo(&out, &undos).unwrap(), with_names(&m));
    // JSON round trip of every op, and defaults filled in.
    let back = EditList::from_json(&list.to_json(), "x".as_ref()).unwrap();
    assert_eq!(back, list);
    let d = EditList::from_json(
        r#"{"format":"voxmix-edits","version":1,"edits":[{"op":"subdivide","component":"c0"},
            {"op":"insert","mean":[0,0],"covariance":[[1,0],[0,1]],"color":[1,1,1]}]}"#,
        "d".as_ref(),
    )
    .unwrap();
    assert_eq!(
        d.edits[0],
        Edit::Subdivide {
            component: "c0".into(),
            spread: 0.5
        }
    );
    let Edit::Insert(n) = &d.edits[1] else {
        panic!()
    };
    assert_eq!(
        (n.name.clone(), n.opacity, n.weight, n.visible),
        (None, None, None, true)
    );
}

#[test]
fn edit_errors_name_index_op_and_field() {
    let m = three();
    let list = EditList::new(vec![
        Edit::Translate {
            component: "c0".into(),
            delta: [0.1, 0.0],
        },
        Edit::Scale {
            component: "c1".into(),
            factors: [1.0, 0.0],
        },
    ]);
    let e = edits::apply(&m, &list).unwrap_err();
    assert!(matches!(
        e,
        EditError::Edit {
            index: 1,
            op: "scale",
            ..
        }
    ));
    let msg = e.to_string();
    assert!(msg.starts_with("edit 1 (`scale`): `factors`:"), "{msg}");
    let list = EditList::new(vec![Edit::Remove {
        component: "c9".into(),
    }]);
    let msg = edits::apply(&m, &list).unwrap_err().to_string();
    assert_eq!(
        msg,
        "edit 0 (`remove`): `component`: no component is named \"c9\"; use one of c0, c1, c2"
    );
    for (text, needle) in [
        (
            r#"{"format":"voxmix-edits","version":1,"edits":[{"op":"translate","component":"c0","delat":[0,0]}]}"#,
            "edits[0]: unknown field `delat`",
        ),
        (
            r#"{"format":"voxmix-edits","version":1,"edits":[{"op":"twist","component":"c0"}]}"#,
            "edits[0]: unknown variant `twist`",
        ),
        (
            r#"{"format":"voxmix-edits","version":1,"edits":[{"op":"insert","mean":[0,0],"covariance":[[1,0],[0,1]],"color":[1,1,1],"alpha":1}]}"#,
            "unknown field `alpha`",
        ),
        (
            r#"{"format":"voxmix-model","version":1,"edits":[]}"#,
            "is this an edit list?",
        ),
        (
            r#"{"format":"voxmix-edits","version":2,"edits":[]}"#,
            "reads version 1",
        ),
        (
            r#"{"format":"voxmix-edits","version":1,"edits":[],"extra":1}"#,
            "unknown field `extra`",
        ),
        ("{\"format\": ", "not JSON"),
    ] {
        let e = EditList::from_json(text, "s.json".as_ref()).unwrap_err();
        let msg = e.to_string();
        assert!(msg.starts_with("s.json: "), "{msg}");
        assert!(msg.contains(needle), "{needle:?} not in {msg}");
    }
}

#[test]
fn edit_list_save_load_atomic() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("session.json");
    let list = EditList::from_json(EXAMPLE, "e".as_ref()).unwrap();
    list.save(&path).unwrap();
    assert_eq!(EditList::load(&path).unwrap(), list);
    let missing = dir.path().join("nope").join("s.json");
    let e = list.save(&missing).unwrap_err();
    assert!(e.to_string().contains("nope"), "{e}");
    assert!(!missing.exists());
    let e = EditList::load(&missing).unwrap_err();
    assert!(matches!(e, EditError::Io { .. }) && e.to_string().contains("s.json"));
    // Only the saved file is in the folder (no stray temporary).
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

/// Geometric operations on a component whose stored covariance is broken name it and the
/// field; non-geometric ones still work (they never touch Σ).
#[test]
fn broken_component_covariance_is_reported() {
    let mut m = three();
    m.components[1].covariance = [[1.0, 2.0], [2.0, 1.0]];
    for r in [
        ops::scale(&m, "c1", [2.0, 2.0]),
        ops::rotate(&m, "c1", 0.1),
        ops::subdivide(&m, "c1", 0.5),
    ] {
        let e = r.unwrap_err();
        assert!(
            matches!(
                e,
                OpError::Invalid {
                    field: "covariance",
                    ..
                }
            ),
            "{e}"
        );
        assert!(
            e.to_string().contains("\"c1\"") && e.to_string().contains("regularize"),
            "{e}"
        );
    }
    assert!(ops::translate(&m, "c1", [0.1, 0.0]).is_ok());
    assert!(ops::recolor(&m, "c1", [0.1, 0.0, 0.0]).is_ok());
}

/// Undo records survive JSON (so an undo stack can be stored in a session file).
#[test]
fn undo_records_serialize() {
    let list = EditList::from_json(EXAMPLE, "e".as_ref()).unwrap();
    let (out, undos) = edits::apply(&three(), &list).unwrap();
    let text = serde_json::to_string(&undos).unwrap();
    let back: Vec<ops::Undo> = serde_json::from_str(&text).unwrap();
    assert_eq!(back, undos);
    assert_eq!(edits::undo(&out, &back).unwrap(), with_names(&three()));
}

/// `--hide-background`: the core at the fullest bin, an exact-zero spike below it and the
/// noise around it are hidden; materials across the value axis (also a broad boundary
/// component that reaches the mode) stay; a background at the high end mirrors the rule.
#[test]
fn background_components_are_the_modes_side() {
    let m = model(vec![
        component("air", 0.4, [0.03, 0.002], [[2.5e-5, 0.0], [0.0, 1e-6]]),
        component("zeros", 0.1, [0.0, 0.0], [[1e-8, 0.0], [0.0, 1e-8]]),
        component("noise", 0.1, [0.04, 0.01], [[2e-4, 0.0], [0.0, 6e-5]]),
        component("tissue", 0.2, [0.27, 0.02], [[1.7e-4, 0.0], [0.0, 1.6e-4]]),
        component("edges", 0.2, [0.27, 0.12], [[0.027, 0.0], [0.0, 0.005]]),
    ]);
    let hide = ops::background_components(&m, [0.031, 0.0015], 3.0);
    assert_eq!(hide, vec!["air", "zeros", "noise"]);
    // Mirrored: background at value' 1.
    let mut r = m.clone();
    for c in r.components.iter_mut() {
        c.mean[0] = 1.0 - c.mean[0];
    }
    assert_eq!(
        ops::background_components(&r, [0.969, 0.0015], 3.0),
        vec!["air", "zeros", "noise"]
    );
    // When every component qualifies, nothing is hidden (the volume has no background).
    let all = model(vec![
        component("a", 0.5, [0.03, 0.002], [[2.5e-5, 0.0], [0.0, 1e-6]]),
        component("b", 0.5, [0.031, 0.002], [[2.5e-5, 0.0], [0.0, 1e-6]]),
    ]);
    assert!(ops::background_components(&all, [0.03, 0.002], 3.0).is_empty());
}

/// A CT-like histogram: 40% at value' 0, 45% air noise in [0, 0.03], 15% material in
/// [0.3, 0.7], with value' mapped through `flip` (identity, or 1 − v for a mirrored scan).
fn ct_histogram(flip: impl Fn(f64) -> f64) -> Histogram2D {
    let mut h = Histogram2D::new([256, 256]);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..4000 {
        h.add([flip(0.0), 0.0], 1.0);
    }
    for _ in 0..4500 {
        let v = rng.random_range(0.0..0.03);
        h.add([flip(v), rng.random_range(0.0..0.02)], 1.0);
    }
    for _ in 0..1500 {
        let v = rng.random_range(0.3..0.7);
        h.add([flip(v), rng.random_range(0.0..0.4)], 1.0);
    }
    h
}

/// 8-bit CT: the fullest bin is the exact-zero spike, whose 3σ margin (σ ≈ 2e-4) misses the
/// air noise next to it. With the Otsu threshold of the value' marginal, the noise (mean on
/// the background's side, its 3σ ellipse containing the mode) is hidden too, while a broad
/// material component whose ellipse also reaches the mode stays (its mean is across).
#[test]
fn hide_background_takes_the_air_noise_next_to_an_exact_zero_spike() {
    let m = model(vec![
        component("zeros", 0.32, [0.0, 0.0002], [[4.7e-8, 0.0], [0.0, 7e-7]]),
        component(
            "noise",
            0.47,
            [0.0122, 0.0088],
            [[1.08e-4, 0.0], [0.0, 2.5e-5]],
        ),
        component("metal", 0.21, [0.396, 0.154], [[0.059, 0.0], [0.0, 0.028]]),
    ]);
    // The histogram: 40% at zero, 45% air noise in [0, 0.03], 15% material in [0.3, 0.7].
    let h = ct_histogram(|v| v);
    let t = ops::otsu_value_threshold(&h).expect("a threshold");
    assert!(t > 0.03 && t < 0.3, "Otsu threshold {t}");
    // Without the threshold only the spike goes; with it the noise goes too.
    assert_eq!(
        ops::background_components(&m, [0.0, 0.0002], 3.0),
        vec!["zeros"]
    );
    let mut hidden = m.clone();
    let (mode, names) = ops::hide_background(&mut hidden, &h).expect("a mode");
    assert!(mode[0] < 1e-3 && mode[1] < 1e-3, "mode {mode:?}");
    assert_eq!(names, vec!["zeros", "noise"]);
    let vis: Vec<bool> = hidden.components.iter().map(|c| c.visible).collect();
    assert_eq!(vis, vec![false, false, true]);
    // Mirrored (background at value' 1, e.g. an inverted scan): the same components go.
    let mut r = m.clone();
    for c in r.components.iter_mut() {
        c.mean[0] = 1.0 - c.mean[0];
    }
    let hr = ct_histogram(|v| 1.0 - v);
    let (_, names) = ops::hide_background(&mut r, &hr).expect("a mode");
    assert_eq!(names, vec!["zeros", "noise"]);
    // One distinct value: no threshold.
    let mut flat = Histogram2D::new([8, 8]);
    flat.add([0.5, 0.5], 3.0);
    assert_eq!(ops::otsu_value_threshold(&flat), None);
}
