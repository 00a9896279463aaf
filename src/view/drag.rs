//! Drag math: a pointer gesture from p₀ to p₁ (feature coordinates) on a component, as one
//! edit of the edit API ([`Edit`]), always computed against the component as it was when the
//! gesture started. The window previews `edit.apply(start_model)` while the button is held and
//! commits the same edit on release, so what the user saw is exactly what the edit list
//! replays.
//!
//! * **move**: translate by p₁ − p₀.
//! * **scale** (major or minor handle): the radius is multiplied by |(p₁ − μ)·v| / |(p₀ − μ)·v|
//!   with v that axis's unit vector (the ratio of the pointer's projections, so grabbing a
//!   handle off-centre does not jump), clamped to [[`MIN_FACTOR`], [`MAX_FACTOR`]].
//! * **rotate**: by the signed angle from p₀ − μ to p₁ − μ.
//! * **insert** (Ctrl+drag on empty histogram): an axis-aligned ETF whose
//!   [`ELLIPSE_SIGMAS`](super::geometry::ELLIPSE_SIGMAS) ellipse fits the dragged box, radii at
//!   least [`MIN_INSERT_RADIUS`].
//! * **nudge** (arrow keys): translate by one histogram bin, ×5 with Shift, ×0.2 with Alt.

use super::geometry::{Part, ELLIPSE_SIGMAS};
use crate::explore::edits::Edit;
use crate::explore::ellipse::Ellipse;
use crate::explore::ops::NewComponent;
use crate::gmm::model::{default_color, Component};

/// Smallest radius factor one scale gesture applies.
pub const MIN_FACTOR: f64 = 1e-3;
/// Largest radius factor one scale gesture applies.
pub const MAX_FACTOR: f64 = 1e3;
/// Smallest radius (feature units) of an ETF drawn by Ctrl+drag.
pub const MIN_INSERT_RADIUS: f64 = 1e-3;

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// The edit for dragging `part` of component `c` (named `name`) from `p0` to `p1`; `None` when
/// the gesture means no change (no motion, or a pointer on the axis line through the centre
/// that gives no ratio or angle).
pub fn drag_edit(
    part: Part,
    name: &str,
    c: &Component,
    p0: [f64; 2],
    p1: [f64; 2],
) -> Option<Edit> {
    if p0 == p1 || !p0.iter().chain(p1.iter()).all(|v| v.is_finite()) {
        return None;
    }
    let component = name.to_string();
    match part {
        Part::Inside => Some(Edit::Translate {
            component,
            delta: sub(p1, p0),
        }),
        Part::Major | Part::Minor => {
            let e = Ellipse::from_covariance(c.covariance).ok()?;
            let axis = e.axes()[usize::from(part == Part::Minor)];
            let d0 = dot(sub(p0, c.mean), axis).abs();
            let d1 = dot(sub(p1, c.mean), axis).abs();
            if d0 <= 1e-12 {
                return None;
            }
            let f = (d1 / d0).clamp(MIN_FACTOR, MAX_FACTOR);
            let factors = if part == Part::Major {
                [f, 1.0]
            } else {
                [1.0, f]
            };
            Some(Edit::Scale { component, factors })
        }
        Part::Rotate => {
            let a = sub(p0, c.mean);
            let b = sub(p1, c.mean);
            if a == [0.0, 0.0] || b == [0.0, 0.0] {
                return None;
            }
            let angle_rad = (a[0] * b[1] - a[1] * b[0]).atan2(dot(a, b));
            Some(Edit::Rotate {
                component,
                angle_rad,
            })
        }
    }
}

/// The insert edit for a Ctrl+drag box from `p0` to `p1` on a model of `k` components.
pub fn insert_edit(k: usize, p0: [f64; 2], p1: [f64; 2]) -> Option<Edit> {
    if !p0.iter().chain(p1.iter()).all(|v| v.is_finite()) {
        return None;
    }
    let mean = [0.5 * (p0[0] + p1[0]), 0.5 * (p0[1] + p1[1])];
    let r = |a: f64, b: f64| ((a - b).abs() / (2.0 * ELLIPSE_SIGMAS)).max(MIN_INSERT_RADIUS);
    let (rx, ry) = (r(p0[0], p1[0]), r(p0[1], p1[1]));
    Some(Edit::Insert(NewComponent {
        name: None,
        mean,
        covariance: [[rx * rx, 0.0], [0.0, ry * ry]],
        color: default_color(k),
        opacity: None,
        weight: None,
        visible: true,
    }))
}

/// A copy of component `c` as an insert edit (the duplicate command): same mean, covariance,
/// colour, opacity and visibility, default weight and name.
pub fn duplicate_edit(c: &Component) -> Edit {
    Edit::Insert(NewComponent {
        name: None,
        mean: c.mean,
        covariance: c.covariance,
        color: c.color,
        opacity: Some(c.opacity),
        weight: None,
        visible: c.visible,
    })
}

/// Step multiplier of an arrow-key nudge.
pub fn nudge_multiplier(shift: bool, alt: bool) -> f64 {
    match (shift, alt) {
        (true, _) => 5.0,
        (false, true) => 0.2,
        (false, false) => 1.0,
    }
}

/// The nudge of component `name` by `dir` (−1, 0 or 1 per axis; y up) with histogram `bins`.
pub fn nudge_edit(name: &str, dir: [i32; 2], bins: [usize; 2], shift: bool, alt: bool) -> Edit {
    let m = nudge_multiplier(shift, alt);
    Edit::Translate {
        component: name.to_string(),
        delta: [
            f64::from(dir[0]) * m / bins[0].max(1) as f64,
            f64::from(dir[1]) * m / bins[1].max(1) as f64,
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::explore::edits::{apply, EditList};
    use crate::explore::{covariance_is_spd, find_component};
    use crate::view::geometry::tests::{comp, model};
    use crate::view::geometry::{handles, hit_test, HistFrame};
    use rand::{Rng, SeedableRng};

    const FRAME: HistFrame = HistFrame {
        min: [0.0, 0.0],
        size: [512.0, 256.0],
    };

    #[test]
    fn move_is_the_pointer_delta_and_equals_the_edit_api() {
        let m = model(vec![comp("a", [0.3, 0.4], [0.05, 0.02], 0.3)]);
        let e = drag_edit(
            Part::Inside,
            "a",
            &m.components[0],
            [0.31, 0.41],
            [0.36, 0.38],
        )
        .expect("moved");
        let (out, _) = e.apply(&m).expect("valid");
        let via_list = apply(&m, &EditList::new(vec![e])).expect("valid").0;
        assert_eq!(out, via_list);
        let mu = out.components[0].mean;
        assert!((mu[0] - 0.35).abs() < 1e-12 && (mu[1] - 0.37).abs() < 1e-12);
        assert_eq!(out.components[0].covariance, m.components[0].covariance);
    }

    #[test]
    fn dragging_the_major_handle_out_to_twice_the_distance_doubles_the_major_radius() {
        let c = comp("a", [0.5, 0.5], [0.08, 0.02], 0.4);
        let m = model(vec![c.clone()]);
        let h = handles(&FRAME, &c).expect("SPD");
        let p0 = FRAME.to_feature(h.major[0]);
        let p1 = [
            c.mean[0] + 2.0 * (p0[0] - c.mean[0]),
            c.mean[1] + 2.0 * (p0[1] - c.mean[1]),
        ];
        let hit = hit_test(&FRAME, &m, h.major[0], Some(0)).expect("handle");
        assert_eq!(hit.part, Part::Major);
        let e = drag_edit(hit.part, "a", &c, p0, p1).expect("scaled");
        let Edit::Scale { factors, .. } = &e else {
            panic!("{e:?}")
        };
        assert!(
            (factors[0] - 2.0).abs() < 1e-9 && factors[1] == 1.0,
            "{factors:?}"
        );
        let out = e.apply(&m).expect("valid").0;
        let el = Ellipse::from_covariance(out.components[0].covariance).expect("SPD");
        assert!((el.radii[0] - 0.16).abs() < 1e-9 && (el.radii[1] - 0.02).abs() < 1e-12);
        assert!((el.angle - 0.4).abs() < 1e-9);
    }

    #[test]
    fn minor_handle_scales_the_minor_radius_only() {
        let c = comp("a", [0.5, 0.5], [0.08, 0.02], -0.7);
        let h = handles(&FRAME, &c).expect("SPD");
        let p0 = FRAME.to_feature(h.minor[1]);
        let p1 = [
            c.mean[0] + 0.5 * (p0[0] - c.mean[0]),
            c.mean[1] + 0.5 * (p0[1] - c.mean[1]),
        ];
        let e = drag_edit(Part::Minor, "a", &c, p0, p1).expect("scaled");
        let out = e.apply(&model(vec![c])).expect("valid").0;
        let el = Ellipse::from_covariance(out.components[0].covariance).expect("SPD");
        assert!((el.radii[0] - 0.08).abs() < 1e-12 && (el.radii[1] - 0.01).abs() < 1e-9);
    }

    #[test]
    fn rotate_turns_by_the_pointer_angle() {
        let c = comp("a", [0.5, 0.5], [0.08, 0.02], 0.1);
        let p0 = [0.6, 0.5];
        let p1 = [0.5, 0.6];
        let e = drag_edit(Part::Rotate, "a", &c, p0, p1).expect("rotated");
        let out = e.apply(&model(vec![c])).expect("valid").0;
        let el = Ellipse::from_covariance(out.components[0].covariance).expect("SPD");
        assert!(
            (el.angle - (0.1 + std::f64::consts::FRAC_PI_2 - std::f64::consts::PI)).abs() < 1e-9
                || (el.angle - (0.1 + std::f64::consts::FRAC_PI_2)).abs() < 1e-9
        );
    }

    #[test]
    fn random_gestures_keep_every_covariance_spd_and_replay_exactly() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut m = model(vec![
            comp("a", [0.3, 0.4], [0.05, 0.02], 0.3),
            comp("b", [0.7, 0.2], [0.02, 0.02], 0.0),
        ]);
        let base = m.clone();
        let mut edits = Vec::new();
        for _ in 0..400 {
            let i = rng.random_range(0..m.components.len());
            let name = crate::explore::component_name(&m, i);
            let c = m.components[i].clone();
            let part =
                [Part::Inside, Part::Major, Part::Minor, Part::Rotate][rng.random_range(0..4)];
            let p0 = [rng.random_range(-0.2..1.2), rng.random_range(-0.2..1.2)];
            let p1 = [rng.random_range(-0.2..1.2), rng.random_range(-0.2..1.2)];
            if let Some(e) = drag_edit(part, &name, &c, p0, p1) {
                let next = e.apply(&m).expect("drag edits always apply").0;
                assert!(next.components.iter().all(covariance_is_spd));
                edits.push(e);
                m = next;
            }
        }
        let replay = apply(&base, &EditList::new(edits)).expect("replays").0;
        assert_eq!(replay, m);
    }

    #[test]
    fn insert_fits_the_box_and_duplicate_copies() {
        let m = model(vec![comp("a", [0.3, 0.4], [0.05, 0.02], 0.3)]);
        let e = insert_edit(1, [0.5, 0.5], [0.7, 0.6]).expect("box");
        let out = e.apply(&m).expect("valid").0;
        let c = &out.components[1];
        assert!((c.mean[0] - 0.6).abs() < 1e-12 && (c.mean[1] - 0.55).abs() < 1e-12);
        assert!((c.covariance[0][0].sqrt() - 0.05).abs() < 1e-12);
        assert!((c.covariance[1][1].sqrt() - 0.025).abs() < 1e-12);
        // A click without motion still gives a small valid ETF.
        let tiny = insert_edit(1, [0.5, 0.5], [0.5, 0.5]).expect("point");
        assert!(tiny.apply(&m).is_ok());
        let d = duplicate_edit(&m.components[0]);
        let out = d.apply(&m).expect("valid").0;
        let i = find_component(&out, "au0").expect("lineage name");
        assert_eq!(out.components[i].covariance, m.components[0].covariance);
        assert_eq!(out.components[i].opacity, m.components[0].opacity);
    }

    #[test]
    fn nudges_step_one_bin_with_modifiers() {
        let e = nudge_edit("a", [1, -1], [256, 128], false, false);
        assert_eq!(
            e,
            Edit::Translate {
                component: "a".into(),
                delta: [1.0 / 256.0, -1.0 / 128.0]
            }
        );
        assert_eq!(nudge_multiplier(true, false), 5.0);
        assert_eq!(nudge_multiplier(false, true), 0.2);
    }

    #[test]
    fn no_motion_is_no_edit() {
        let c = comp("a", [0.5, 0.5], [0.08, 0.02], 0.1);
        for part in [Part::Inside, Part::Major, Part::Minor, Part::Rotate] {
            assert_eq!(drag_edit(part, "a", &c, [0.6, 0.5], [0.6, 0.5]), None);
        }
        assert_eq!(
            drag_edit(Part::Major, "a", &c, [0.5, 0.5], [0.7, 0.5]),
            None
        );
    }
}
