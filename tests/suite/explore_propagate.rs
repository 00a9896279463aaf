//! Propagation of adjusted ETFs through a time series (docs/series.md#propagation, eqs. 15–17).
//!
//! Tolerances are relative: covariances to ‖Σ‖ (largest entry), means to the component's
//! scale √‖Σ‖.
#![allow(clippy::unwrap_used)] // tests may unwrap

use crate::support;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;
use support::models::{component, mat_norm, mat_rel_diff, model};
use voxmix::explore::edits::{self, Edit, EditList};
use voxmix::explore::ellipse::{compose, Ellipse};
use voxmix::explore::ops::NewComponent;
use voxmix::explore::propagate::{
    anchor_of, propagate_edits, propagate_step, transfer, transfer_matrix, PropagateError, Transfer,
};
use voxmix::gmm::model::{Component, Model};
use voxmix::tf::etf::Etf;

/// A component with colour (0.2, 0.7, 0.9) and opacity 0.7, so that both are seen to travel.
fn comp(name: &str, w: f64, mean: [f64; 2], cov: [[f64; 2]; 2]) -> Component {
    Component {
        color: [0.2, 0.7, 0.9],
        opacity: 0.7,
        ..component(name, w, mean, cov)
    }
}

/// Random covariances of major radius 10^-2.5 … 10^-0.5.
fn random_cov(rng: &mut ChaCha8Rng, max_log_cond: f64) -> [[f64; 2]; 2] {
    support::models::random_cov(rng, -2.5..-0.5, max_log_cond)
}

/// A suggestive model with components c0..c{k-1}, random means and covariances.
fn random_model(rng: &mut ChaCha8Rng, k: usize, max_log_cond: f64) -> Model {
    let w = 1.0 / k as f64;
    model(
        (0..k)
            .map(|i| {
                let mean = [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)];
                comp(&format!("c{i}"), w, mean, random_cov(rng, max_log_cond))
            })
            .collect(),
    )
}

/// `m` moved a little: a smooth change of every component, as between time steps (means
/// by ≤ 0.05, radii by factors 0.8..1.25, axes turned by ≤ 0.1 rad, weights by 0.5..2).
fn perturb(rng: &mut ChaCha8Rng, m: &Model) -> Model {
    let mut out = m.clone();
    for c in &mut out.components {
        c.mean[0] += rng.random_range(-0.05..0.05);
        c.mean[1] += rng.random_range(-0.05..0.05);
        let e = Ellipse::from_covariance(c.covariance).unwrap();
        c.covariance = compose(
            [
                e.radii[0] * rng.random_range(0.8..1.25),
                e.radii[1] * rng.random_range(0.8..1.25),
            ],
            e.angle + rng.random_range(-0.1..0.1),
        );
        c.weight *= rng.random_range(0.5..2.0);
    }
    let s: f64 = out.components.iter().map(|c| c.weight).sum();
    for c in &mut out.components {
        c.weight /= s;
    }
    out
}

/// Largest relative difference of means and covariances (and exact equality of everything
/// that must travel unchanged), component by component.
fn model_diff(a: &Model, b: &Model) -> f64 {
    assert_eq!(a.components.len(), b.components.len());
    let mut worst: f64 = 0.0;
    for (x, y) in a.components.iter().zip(&b.components) {
        assert_eq!(x.name, y.name);
        assert_eq!(
            (x.color, x.opacity, x.visible),
            (y.color, y.opacity, y.visible)
        );
        let s = mat_norm(y.covariance).sqrt();
        let dm = (x.mean[0] - y.mean[0])
            .abs()
            .max((x.mean[1] - y.mean[1]).abs())
            / s;
        worst = worst.max(dm).max(mat_rel_diff(x.covariance, y.covariance));
        worst = worst.max((x.weight - y.weight).abs());
    }
    worst
}

fn mul(a: [[f64; 2]; 2], b: [[f64; 2]; 2]) -> [[f64; 2]; 2] {
    let mut c = [[0.0; 2]; 2];
    for i in 0..2 {
        for j in 0..2 {
            c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j];
        }
    }
    c
}

fn t(a: [[f64; 2]; 2]) -> [[f64; 2]; 2] {
    [[a[0][0], a[1][0]], [a[0][1], a[1][1]]]
}

/// A = L_{t+1} L_t⁻¹ maps Σ_t to Σ_{t+1}: A Σ_t Aᵀ = Σ_{t+1} to 1e-12 relative (conditions
/// up to 1e4, where the explicit product's rounding ε·cond(A)² stays small).
#[test]
fn transfer_matrix_maps_covariances() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut worst: f64 = 0.0;
    for _ in 0..10_000 {
        let (s0, s1) = (random_cov(&mut rng, 4.0), random_cov(&mut rng, 4.0));
        let a = transfer_matrix(s0, s1).unwrap();
        assert_eq!(a[0][1], 0.0, "lower triangular");
        worst = worst.max(mat_rel_diff(mul(mul(a, s0), t(a)), s1));
    }
    assert!(worst <= 1e-12, "{worst:e}");
    assert!(transfer_matrix([[1.0, 2.0], [2.0, 1.0]], [[1.0, 0.0], [0.0, 1.0]]).is_none());
}

/// Unedited components reproduce the next step's suggestive model (1e-12), coherent and
/// direct alike for the means; the weights too.
#[test]
fn unedited_model_reproduces_suggestive() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for _ in 0..500 {
        let m0 = random_model(&mut rng, 4, 8.0);
        let m1 = perturb(&mut rng, &m0);
        let p = propagate_step(&m0, &m1, &m0, Transfer::Coherent).unwrap();
        assert!(model_diff(&p, &m1) <= 1e-12, "{}", model_diff(&p, &m1));
        assert!(p.fit.is_none());
        let d = propagate_step(&m0, &m1, &m0, Transfer::Direct).unwrap();
        for (x, y) in d.components.iter().zip(&m1.components) {
            assert!(
                (x.mean[0] - y.mean[0]).abs() <= 1e-15 && (x.mean[1] - y.mean[1]).abs() <= 1e-15
            );
        }
    }
}

/// A random edit session on step t's model (every op kind).
fn random_edits(rng: &mut ChaCha8Rng, m: &Model) -> Model {
    let mut list = vec![
        Edit::Translate {
            component: "c0".into(),
            delta: [rng.random_range(-0.1..0.1), 0.02],
        },
        Edit::Scale {
            component: "c1".into(),
            factors: [rng.random_range(0.3..3.0), rng.random_range(0.3..3.0)],
        },
        Edit::Rotate {
            component: "c2".into(),
            angle_rad: rng.random_range(-3.0..3.0),
        },
        Edit::Recolor {
            component: "c3".into(),
            color: [1.0, 0.0, 0.0],
        },
        Edit::SetOpacity {
            component: "c1".into(),
            opacity: 3.0,
        },
        Edit::SetVisibility {
            component: "c0".into(),
            visible: false,
        },
        Edit::Subdivide {
            component: "c3".into(),
            spread: rng.random_range(0.1..0.9),
        },
        Edit::Insert(NewComponent {
            name: None,
            mean: [rng.random(), rng.random()],
            covariance: random_cov(rng, 4.0),
            color: [0.0, 1.0, 0.0],
            opacity: None,
            weight: None,
            visible: true,
        }),
    ];
    if rng.random_bool(0.5) {
        list.push(Edit::Remove {
            component: "c2".into(),
        });
    }
    edits::apply(m, &EditList::new(list)).unwrap().0
}

/// Forward t → t+1 then backward t+1 → t returns the edit (1e-10), also with subdivided
/// and inserted (lineage-named) components, whose anchors are the same at both steps.
/// Components whose forward image reaches the condition cap (1e12: an edited cond-1e8
/// ellipse under a cond-100 map) are rebuilt rounder by design and cannot come back; they are
/// counted, not compared (1 of 5500 with this seed; at most 1 in 1000 allowed).
#[test]
fn forward_then_backward_round_trips() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let mut worst: f64 = 0.0;
    let (mut capped, mut total) = (0, 0);
    for _ in 0..500 {
        let m0 = random_model(&mut rng, 4, 6.0);
        let m1 = perturb(&mut rng, &m0);
        let adj = random_edits(&mut rng, &m0);
        for mode in [Transfer::Coherent, Transfer::Direct] {
            let fwd = propagate_step(&m0, &m1, &adj, mode).unwrap();
            let back = propagate_step(&m1, &m0, &fwd, mode).unwrap();
            for ((x, y), f) in back
                .components
                .iter()
                .zip(&adj.components)
                .zip(&fwd.components)
            {
                Etf::from_component(f).unwrap();
                total += 1;
                let e = Ellipse::from_covariance(f.covariance).unwrap();
                if (e.radii[0] / e.radii[1]).powi(2) > 1e11 {
                    capped += 1;
                    continue;
                }
                let s = mat_norm(y.covariance).sqrt();
                let dm = (x.mean[0] - y.mean[0])
                    .abs()
                    .max((x.mean[1] - y.mean[1]).abs())
                    / s;
                worst = worst.max(dm).max(mat_rel_diff(x.covariance, y.covariance));
                worst = worst.max((x.weight - y.weight).abs());
                assert_eq!(
                    (&x.name, x.color, x.opacity, x.visible),
                    (&y.name, y.color, y.opacity, y.visible)
                );
            }
        }
    }
    println!("{capped} of {total} components capped");
    assert!(capped * 1000 <= total, "{capped} of {total} capped");
    assert!(worst <= 1e-10, "{worst:e}");
}

/// Equal suggestive models at both steps: the adjusted model is returned unchanged (1e-12).
#[test]
fn identity_when_steps_are_equal() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    for _ in 0..500 {
        let m0 = random_model(&mut rng, 4, 8.0);
        let adj = random_edits(&mut rng, &m0);
        for mode in [Transfer::Coherent, Transfer::Direct] {
            let p = propagate_step(&m0, &m0, &adj, mode).unwrap();
            assert!(
                model_diff(&p, &adj) <= 1e-12,
                "{mode:?}: {}",
                model_diff(&p, &adj)
            );
        }
    }
}

/// When every covariance is unchanged between the steps (L_t = L_{t+1}, only means move),
/// A = I and coherent transfer equals direct transfer (1e-12).
#[test]
fn direct_equals_coherent_when_a_is_identity() {
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    for _ in 0..500 {
        let m0 = random_model(&mut rng, 4, 8.0);
        let mut m1 = m0.clone();
        for c in &mut m1.components {
            c.mean[0] += rng.random_range(-0.1..0.1);
            c.mean[1] += rng.random_range(-0.1..0.1);
        }
        let adj = random_edits(&mut rng, &m0);
        let c = propagate_step(&m0, &m1, &adj, Transfer::Coherent).unwrap();
        let d = propagate_step(&m0, &m1, &adj, Transfer::Direct).unwrap();
        assert!(model_diff(&c, &d) <= 1e-12, "{}", model_diff(&c, &d));
    }
}

/// Direct transfer copies Σ̃ and keeps the offset μ̃ − μ (exactly up to one rounding).
#[test]
fn direct_transfer_keeps_offset_and_shape() {
    let (mf, sf) = ([0.3, 0.2], [[0.01, 0.002], [0.002, 0.003]]);
    let (mt, st) = ([0.35, 0.1], [[0.02, -0.001], [-0.001, 0.001]]);
    let adj = ([0.32, 0.25], [[0.004, 0.0], [0.0, 0.009]]);
    let (m, s) = transfer((mf, sf), (mt, st), adj, Transfer::Direct).unwrap();
    assert_eq!(s, adj.1);
    assert!((m[0] - 0.37).abs() <= 1e-15 && (m[1] - 0.15).abs() <= 1e-15);
    // Coherent: the offset is mapped by A.
    let a = transfer_matrix(sf, st).unwrap();
    let (m, s) = transfer((mf, sf), (mt, st), adj, Transfer::Coherent).unwrap();
    let d = [0.02, 0.05];
    let want = [
        mt[0] + a[0][0] * d[0],
        mt[1] + a[1][0] * d[0] + a[1][1] * d[1],
    ];
    assert!((m[0] - want[0]).abs() <= 1e-15 && (m[1] - want[1]).abs() <= 1e-15);
    assert!(mat_rel_diff(s, mul(mul(a, adj.1), t(a))) <= 1e-14);
}

/// Stiff covariances (condition 1e10) with unrelated orientations at the two steps, the
/// worst case for A: outputs are SPD and accepted as ETFs, and an unedited component maps
/// onto Σ_{t+1} (1e-9 of ‖Σ‖; rounding ε·cond(L_t)·cond(L_{t+1})).
#[test]
fn stiff_covariances_stay_spd() {
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let stiff = |rng: &mut ChaCha8Rng| {
        let r0 = 10f64.powf(rng.random_range(-2.0..-0.5));
        compose([r0, r0 * 1e-5], rng.random_range(-PI..PI))
    };
    let mut worst: f64 = 0.0;
    for _ in 0..5000 {
        let m0 = model(vec![comp("c0", 1.0, [0.5, 0.5], stiff(&mut rng))]);
        let m1 = model(vec![comp("c0", 1.0, [0.52, 0.49], stiff(&mut rng))]);
        let adj = model(vec![
            comp("c0", 0.5, [0.5, 0.51], stiff(&mut rng)),
            comp("c0a", 0.5, [0.49, 0.5], m0.components[0].covariance),
        ]);
        for mode in [Transfer::Coherent, Transfer::Direct] {
            let fwd = propagate_step(&m0, &m1, &adj, mode).unwrap();
            for c in &fwd.components {
                Etf::from_component(c).unwrap_or_else(|e| panic!("{:?}: {e}", c.covariance));
            }
            if mode == Transfer::Coherent {
                worst = worst.max(mat_rel_diff(
                    fwd.components[1].covariance,
                    m1.components[0].covariance,
                ));
            }
        }
    }
    assert!(worst <= 1e-9, "{worst:e}");
}

/// Stiff (condition 1e10) components changing smoothly along a series of 8 steps, with
/// edits: every propagated covariance is SPD, and propagating the last step back to the
/// adjusted one returns the edit to 1e-6 of ‖Σ‖ (each map rounds at ε·cond(A)², and
/// cond(A) grows with the turn of a stiff ellipse relative to its thickness).
#[test]
fn stiff_series_round_trips() {
    let mut rng = ChaCha8Rng::seed_from_u64(18);
    let mut worst: f64 = 0.0;
    for _ in 0..200 {
        let base = model(
            (0..3)
                .map(|i| {
                    let r0 = 10f64.powf(rng.random_range(-2.0..-0.5));
                    let cov = compose([r0, r0 * 1e-5], rng.random_range(-PI..PI));
                    comp(
                        &format!("c{i}"),
                        1.0 / 3.0,
                        [rng.random(), rng.random()],
                        cov,
                    )
                })
                .collect(),
        );
        let mut series = vec![base];
        for _ in 0..7 {
            let mut next = series.last().unwrap().clone();
            for c in &mut next.components {
                let e = Ellipse::from_covariance(c.covariance).unwrap();
                c.covariance = compose(
                    [
                        e.radii[0] * rng.random_range(0.9..1.1),
                        e.radii[1] * rng.random_range(0.9..1.1),
                    ],
                    e.angle + rng.random_range(-1e-4..1e-4),
                );
                c.mean[0] += rng.random_range(-0.01..0.01);
            }
            series.push(next);
        }
        let list = EditList::new(vec![
            Edit::Rotate {
                component: "c0".into(),
                angle_rad: 1e-5,
            },
            Edit::Scale {
                component: "c1".into(),
                factors: [1.5, 2.0],
            },
            Edit::Subdivide {
                component: "c2".into(),
                spread: 0.5,
            },
        ]);
        let adj = edits::apply(&series[0], &list).unwrap().0;
        let out = propagate_edits(&series, 0, &adj, Transfer::Coherent).unwrap();
        for m in &out {
            for c in &m.components {
                Etf::from_component(c).unwrap();
            }
        }
        let back = propagate_edits(&series, 7, &out[7], Transfer::Coherent).unwrap();
        for (x, y) in back[0].components.iter().zip(&adj.components) {
            worst = worst.max(mat_rel_diff(x.covariance, y.covariance));
        }
    }
    assert!(worst <= 1e-6, "{worst:e}");
}

/// Lineage by name, the Mahalanobis fallback, and `c12` not following `c1`.
#[test]
fn anchors_follow_names_then_distance() {
    let cov = [[0.001, 0.0], [0.0, 0.001]];
    let mut cs: Vec<Component> = (0..13)
        .map(|i| comp(&format!("c{i}"), 1.0 / 13.0, [0.07 * i as f64, 0.5], cov))
        .collect();
    cs[12].mean = [0.9, 0.9];
    let m = model(cs);
    let at = |name: &str, mean: [f64; 2]| anchor_of(&m, &comp(name, 0.1, mean, cov));
    assert_eq!(at("c1", [0.0, 0.0]), Some(1));
    assert_eq!(at("c1a", [0.9, 0.9]), Some(1));
    assert_eq!(at("c1ab", [0.9, 0.9]), Some(1));
    assert_eq!(at("c1u0", [0.9, 0.9]), Some(1));
    assert_eq!(at("c12a", [0.0, 0.5]), Some(12));
    assert_eq!(at("vessel", [0.7, 0.5]), Some(10));
    // "c13" is not a child of "c1": no lineage, nearest is c12 at (0.9, 0.9).
    assert_eq!(at("c13", [0.88, 0.91]), Some(12));
}

/// A component inserted by name near c1 moves with c1 at the next step.
#[test]
fn inserted_component_follows_its_anchor() {
    let cov = [[0.001, 0.0], [0.0, 0.001]];
    let m0 = model(vec![
        comp("c0", 0.5, [0.2, 0.2], cov),
        comp("c1", 0.5, [0.8, 0.8], cov),
    ]);
    let mut m1 = m0.clone();
    m1.components[1].mean = [0.7, 0.9];
    let mut adj = m0.clone();
    adj.components.push(comp("vessel", 0.2, [0.75, 0.8], cov));
    let p = propagate_step(&m0, &m1, &adj, Transfer::Coherent).unwrap();
    let v = &p.components[2];
    assert!((v.mean[0] - 0.65).abs() <= 1e-15 && (v.mean[1] - 0.9).abs() <= 1e-15);
    let s: f64 = p.components.iter().map(|c| c.weight).sum();
    assert!((s - 1.0).abs() <= 1e-15);
}

/// propagate_edits: the adjusted step is kept, the others equal step-by-step propagation,
/// and propagating the last step's result back to the start returns the edit (1e-10).
#[test]
fn propagate_edits_covers_all_steps() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for _ in 0..50 {
        let mut series = vec![random_model(&mut rng, 4, 6.0)];
        for _ in 0..6 {
            let next = perturb(&mut rng, series.last().unwrap());
            series.push(next);
        }
        let at = rng.random_range(0..series.len());
        let adj = random_edits(&mut rng, &series[at]);
        let out = propagate_edits(&series, at, &adj, Transfer::Coherent).unwrap();
        assert_eq!(out.len(), series.len());
        assert_eq!(out[at], adj);
        if at + 1 < series.len() {
            let one = propagate_step(&series[at], &series[at + 1], &adj, Transfer::Coherent);
            assert_eq!(out[at + 1], one.unwrap());
        }
        if at > 0 {
            let one = propagate_step(&series[at], &series[at - 1], &adj, Transfer::Coherent);
            assert_eq!(out[at - 1], one.unwrap());
        }
        let last = series.len() - 1;
        let back = propagate_edits(&series, last, &out[last], Transfer::Coherent).unwrap();
        assert!(
            model_diff(&back[at], &adj) <= 1e-10,
            "{}",
            model_diff(&back[at], &adj)
        );
    }
}

#[test]
fn propagation_errors_name_step_and_component() {
    let cov = [[0.001, 0.0], [0.0, 0.001]];
    let good = model(vec![comp("c0", 1.0, [0.2, 0.2], cov)]);
    let bad = model(vec![comp("c0", 1.0, [0.2, 0.2], [[1.0, 2.0], [2.0, 1.0]])]);
    let e =
        propagate_edits(&[good.clone(), bad.clone()], 0, &good, Transfer::Coherent).unwrap_err();
    assert!(matches!(e, PropagateError::Component { .. }));
    let msg = e.to_string();
    assert!(
        msg.starts_with("suggestive model of step 1, component \"c0\""),
        "{msg}"
    );
    let e = propagate_edits(std::slice::from_ref(&good), 1, &good, Transfer::Coherent).unwrap_err();
    assert_eq!(
        e,
        PropagateError::StepOutOfRange {
            adjusted_at: 1,
            steps: 1
        }
    );
    let e = propagate_step(&good, &good, &bad, Transfer::Direct).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("adjusted model, component \"c0\""),
        "{e}"
    );
    // Steps that share no component: copied unchanged.
    let other = model(vec![comp("d0", 1.0, [0.5, 0.5], cov)]);
    let p = propagate_step(&good, &other, &good, Transfer::Coherent).unwrap();
    assert_eq!(p.components, good.components);
}
