//! The histogram's screen geometry: feature coordinates ↔ window pixels, the ellipse of a
//! component as drawn, its handles, and hit-testing.
//!
//! The histogram panel shows the unit square of normalized features, value' along x
//! (rightwards) and gradient' along y (upwards, so screen y is flipped). A component is drawn
//! as its [`ELLIPSE_SIGMAS`]-σ ellipse (Mahalanobis distance 2). The selected component has
//! handles: two on the major axis and two on the minor axis (at the ellipse), which scale that
//! radius, and a rotation handle [`ROTATE_OFFSET_PX`] pixels beyond the first major handle.
//! Handles are hit within [`HANDLE_RADIUS_PX`] pixels; the inside of an ellipse is hit when
//! the pointer's Mahalanobis distance is at most [`ELLIPSE_SIGMAS`], the component with the
//! smallest distance winning where ellipses overlap.

use crate::explore::ellipse::Ellipse;
use crate::gmm::model::{Component, Model};

/// Mahalanobis radius at which ellipses are drawn and grabbed.
pub const ELLIPSE_SIGMAS: f64 = 2.0;
/// Pick radius of a handle in pixels.
pub const HANDLE_RADIUS_PX: f64 = 7.0;
/// Distance in pixels of the rotation handle beyond the major-axis handle.
pub const ROTATE_OFFSET_PX: f64 = 18.0;

/// Where the unit feature square lies in the window (pixels, y down).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HistFrame {
    /// Top-left corner in pixels.
    pub min: [f64; 2],
    /// Width and height in pixels (> 0).
    pub size: [f64; 2],
}

impl HistFrame {
    /// The window pixel of feature point `f`.
    pub fn to_screen(&self, f: [f64; 2]) -> [f64; 2] {
        [
            self.min[0] + f[0] * self.size[0],
            self.min[1] + (1.0 - f[1]) * self.size[1],
        ]
    }

    /// The feature point under window pixel `s`.
    pub fn to_feature(&self, s: [f64; 2]) -> [f64; 2] {
        [
            (s[0] - self.min[0]) / self.size[0],
            1.0 - (s[1] - self.min[1]) / self.size[1],
        ]
    }

    /// A feature-space displacement for a pixel displacement `d`.
    pub fn delta_to_feature(&self, d: [f64; 2]) -> [f64; 2] {
        [d[0] / self.size[0], -d[1] / self.size[1]]
    }

    /// Whether pixel `s` lies inside the frame.
    pub fn contains(&self, s: [f64; 2]) -> bool {
        s[0] >= self.min[0]
            && s[1] >= self.min[1]
            && s[0] <= self.min[0] + self.size[0]
            && s[1] <= self.min[1] + self.size[1]
    }
}

/// Which part of a component the pointer is on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Inside the ellipse: drag moves.
    Inside,
    /// A major-axis handle: drag scales the major radius.
    Major,
    /// A minor-axis handle: drag scales the minor radius.
    Minor,
    /// The rotation handle.
    Rotate,
}

/// A hit: component index and part.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Hit {
    /// Component index in the model.
    pub index: usize,
    /// The part hit.
    pub part: Part,
}

/// Handle positions of a component, in window pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Handles {
    /// The mean.
    pub centre: [f64; 2],
    /// Ends of the major axis at the drawn ellipse.
    pub major: [[f64; 2]; 2],
    /// Ends of the minor axis at the drawn ellipse.
    pub minor: [[f64; 2]; 2],
    /// The rotation handle.
    pub rotate: [f64; 2],
}

/// The drawn ellipse in window pixels: centre, semi-axes and the angle of the first semi-axis
/// from +x towards +y (screen y down), as egui's ellipse shape takes them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScreenEllipse {
    /// Centre in pixels.
    pub centre: [f64; 2],
    /// Semi-axes in pixels, first ≥ second.
    pub radii: [f64; 2],
    /// Angle of the first semi-axis in radians (screen coordinates).
    pub angle: f64,
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = sub(a, b);
    d[0].hypot(d[1])
}

/// The [`ELLIPSE_SIGMAS`] ellipse of `c` as drawn in `frame`: the covariance mapped by the
/// (anisotropic, y-flipped) frame scale and decomposed again. `None` for a covariance that is
/// not SPD.
pub fn screen_ellipse(frame: &HistFrame, c: &Component) -> Option<ScreenEllipse> {
    let s = [frame.size[0], -frame.size[1]];
    let m = c.covariance;
    let k2 = ELLIPSE_SIGMAS * ELLIPSE_SIGMAS;
    let cov = [
        [k2 * s[0] * s[0] * m[0][0], k2 * s[0] * s[1] * m[0][1]],
        [k2 * s[0] * s[1] * m[0][1], k2 * s[1] * s[1] * m[1][1]],
    ];
    let e = Ellipse::from_covariance(cov).ok()?;
    Some(ScreenEllipse {
        centre: frame.to_screen(c.mean),
        radii: e.radii,
        angle: e.angle,
    })
}

/// The handles of `c` in `frame` (module docs); `None` for a covariance that is not SPD.
pub fn handles(frame: &HistFrame, c: &Component) -> Option<Handles> {
    let e = Ellipse::from_covariance(c.covariance).ok()?;
    let [v1, v2] = e.axes();
    let at = |v: [f64; 2], r: f64, sign: f64| {
        frame.to_screen([
            c.mean[0] + sign * ELLIPSE_SIGMAS * r * v[0],
            c.mean[1] + sign * ELLIPSE_SIGMAS * r * v[1],
        ])
    };
    let centre = frame.to_screen(c.mean);
    let major = [at(v1, e.radii[0], 1.0), at(v1, e.radii[0], -1.0)];
    let minor = [at(v2, e.radii[1], 1.0), at(v2, e.radii[1], -1.0)];
    let d = sub(major[0], centre);
    let len = d[0].hypot(d[1]);
    let dir = if len > 1e-9 {
        [d[0] / len, d[1] / len]
    } else {
        [1.0, 0.0]
    };
    let rotate = [
        major[0][0] + ROTATE_OFFSET_PX * dir[0],
        major[0][1] + ROTATE_OFFSET_PX * dir[1],
    ];
    Some(Handles {
        centre,
        major,
        minor,
        rotate,
    })
}

/// Squared Mahalanobis distance of feature point `f` from `c` (∞ when Σ is not SPD).
pub fn mahalanobis2(c: &Component, f: [f64; 2]) -> f64 {
    let m = c.covariance;
    let det = crate::tf::etf::det_sym2(m[0][0], m[0][1], m[1][1]);
    if !(det > 0.0 && det.is_finite()) {
        return f64::INFINITY;
    }
    let d = sub(f, c.mean);
    (m[1][1] * d[0] * d[0] - 2.0 * m[0][1] * d[0] * d[1] + m[0][0] * d[1] * d[1]) / det
}

/// What pixel `p` hits: a handle of the `selected` component first (nearest handle within
/// [`HANDLE_RADIUS_PX`]), else the inside of the component with the smallest Mahalanobis
/// distance ≤ [`ELLIPSE_SIGMAS`]; `None` over empty histogram.
pub fn hit_test(
    frame: &HistFrame,
    model: &Model,
    p: [f64; 2],
    selected: Option<usize>,
) -> Option<Hit> {
    if let Some(index) = selected.filter(|&i| i < model.components.len()) {
        if let Some(h) = handles(frame, &model.components[index]) {
            let mut best: Option<(f64, Part)> = None;
            let cands = [
                (h.rotate, Part::Rotate),
                (h.major[0], Part::Major),
                (h.major[1], Part::Major),
                (h.minor[0], Part::Minor),
                (h.minor[1], Part::Minor),
            ];
            for (q, part) in cands {
                let d = dist(p, q);
                if d <= HANDLE_RADIUS_PX && best.is_none_or(|(b, _)| d < b) {
                    best = Some((d, part));
                }
            }
            if let Some((_, part)) = best {
                return Some(Hit { index, part });
            }
        }
    }
    let f = frame.to_feature(p);
    let limit = ELLIPSE_SIGMAS * ELLIPSE_SIGMAS;
    model
        .components
        .iter()
        .enumerate()
        .map(|(i, c)| (i, mahalanobis2(c, f)))
        .filter(|(_, d)| *d <= limit)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(index, _)| Hit {
            index,
            part: Part::Inside,
        })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::explore::ellipse::compose;
    use crate::gmm::model::{FeatureSpace, MODEL_FORMAT, MODEL_VERSION};

    pub(crate) fn comp(name: &str, mean: [f64; 2], radii: [f64; 2], angle: f64) -> Component {
        Component {
            name: name.into(),
            weight: 0.5,
            mean,
            covariance: compose(radii, angle),
            color: [1.0, 0.5, 0.2],
            opacity: 0.5,
            visible: true,
        }
    }

    pub(crate) fn model(components: Vec<Component>) -> Model {
        let w = 1.0 / components.len() as f64;
        Model {
            format: MODEL_FORMAT.into(),
            version: MODEL_VERSION,
            feature_space: FeatureSpace::value_gradient([0.0, 255.0], 10.0),
            components: components
                .into_iter()
                .map(|c| Component { weight: w, ..c })
                .collect(),
            fit: None,
        }
    }

    const FRAME: HistFrame = HistFrame {
        min: [100.0, 50.0],
        size: [400.0, 200.0],
    };

    #[test]
    fn frame_round_trips_and_flips_y() {
        let f = [0.25, 0.75];
        let s = FRAME.to_screen(f);
        assert_eq!(s, [200.0, 100.0]);
        let back = FRAME.to_feature(s);
        assert!((back[0] - f[0]).abs() < 1e-15 && (back[1] - f[1]).abs() < 1e-15);
        assert_eq!(FRAME.to_screen([0.0, 0.0]), [100.0, 250.0]);
        assert_eq!(FRAME.delta_to_feature([40.0, 20.0]), [0.1, -0.1]);
    }

    #[test]
    fn inside_hits_the_nearest_centre_and_misses_outside() {
        let m = model(vec![
            comp("a", [0.3, 0.5], [0.1, 0.05], 0.0),
            comp("b", [0.4, 0.5], [0.1, 0.05], 0.0),
        ]);
        let on = |f: [f64; 2]| hit_test(&FRAME, &m, FRAME.to_screen(f), None);
        assert_eq!(on([0.31, 0.5]).map(|h| h.index), Some(0));
        assert_eq!(on([0.39, 0.5]).map(|h| h.index), Some(1));
        assert_eq!(on([0.3, 0.5]).map(|h| h.part), Some(Part::Inside));
        // 2σ along y is 0.1: just inside and just outside.
        assert!(on([0.3, 0.599]).is_some());
        assert!(on([0.3, 0.601]).is_none());
        assert!(on([0.9, 0.9]).is_none());
    }

    #[test]
    fn handles_sit_on_the_drawn_ellipse_and_are_hit() {
        let c = comp("a", [0.5, 0.5], [0.1, 0.04], 0.6);
        let m = model(vec![c.clone()]);
        let h = handles(&FRAME, &c).expect("SPD");
        // Every axis handle is at Mahalanobis distance ELLIPSE_SIGMAS.
        for q in h.major.iter().chain(h.minor.iter()) {
            let d = mahalanobis2(&c, FRAME.to_feature(*q)).sqrt();
            assert!((d - ELLIPSE_SIGMAS).abs() < 1e-9, "{d}");
        }
        assert!((dist(h.rotate, h.major[0]) - ROTATE_OFFSET_PX).abs() < 1e-9);
        let hit = |p: [f64; 2], sel| hit_test(&FRAME, &m, p, sel);
        assert_eq!(hit(h.major[1], Some(0)).map(|x| x.part), Some(Part::Major));
        assert_eq!(
            hit([h.minor[0][0] + 3.0, h.minor[0][1]], Some(0)).map(|x| x.part),
            Some(Part::Minor)
        );
        assert_eq!(hit(h.rotate, Some(0)).map(|x| x.part), Some(Part::Rotate));
        // Without a selection handles are not live; the rotate handle lies outside.
        assert_eq!(hit(h.rotate, None), None);
        assert_eq!(hit(h.centre, Some(0)).map(|x| x.part), Some(Part::Inside));
    }

    #[test]
    fn screen_ellipse_matches_mapped_boundary_points() {
        let c = comp("a", [0.4, 0.6], [0.08, 0.02], -0.9);
        let e = screen_ellipse(&FRAME, &c).expect("SPD");
        // Points on the screen ellipse map back to Mahalanobis distance ELLIPSE_SIGMAS.
        for k in 0..16 {
            let t = k as f64 * std::f64::consts::TAU / 16.0;
            let (s, co) = e.angle.sin_cos();
            let (x, y) = (e.radii[0] * t.cos(), e.radii[1] * t.sin());
            let p = [e.centre[0] + co * x - s * y, e.centre[1] + s * x + co * y];
            let d = mahalanobis2(&c, FRAME.to_feature(p)).sqrt();
            assert!((d - ELLIPSE_SIGMAS).abs() < 1e-9, "{d}");
        }
    }

    #[test]
    fn degenerate_covariance_is_never_hit() {
        let mut c = comp("a", [0.5, 0.5], [0.1, 0.1], 0.0);
        c.covariance = [[0.0, 0.0], [0.0, 0.0]];
        let m = model(vec![c.clone()]);
        assert!(handles(&FRAME, &c).is_none());
        assert!(hit_test(&FRAME, &m, FRAME.to_screen([0.5, 0.5]), Some(0)).is_none());
    }
}
