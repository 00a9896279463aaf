//! The initial-opacity rule (docs/image-model.md#initial-opacity) on synthetic histograms:
//! an air spike, a broad boundary component whose tail reaches the air, and a compact object.

use voxmix::features::histogram::Histogram2D;
use voxmix::gmm::model::{Component, FeatureSpace, Model};
use voxmix::tf::opacity::{
    apply_opacity_rule, depth_per_opacity, mean_chord, OpacityRule, DEFAULT_HAZE_DEPTH,
    DEFAULT_MAX_OPACITY, DEFAULT_OWN_DEPTH,
};

fn comp(name: &str, w: f64, mean: [f64; 2], var: [f64; 2], visible: bool) -> Component {
    Component {
        name: name.into(),
        weight: w,
        mean,
        covariance: [[var[0], 0.0], [0.0, var[1]]],
        color: [1.0, 1.0, 1.0],
        opacity: w,
        visible,
    }
}

/// Air (hidden, 70% of the voxels near value' 0.05), a broad boundary (20%, mean 0.3, whose
/// tail reaches the air) and a compact object (10% at value' 0.8).
fn scene() -> (Model, Histogram2D) {
    let model = Model {
        format: "voxmix-model".into(),
        version: 1,
        feature_space: FeatureSpace::value_gradient([0.0, 1.0], 1.0),
        components: vec![
            comp("air", 0.7, [0.05, 0.02], [1e-4, 1e-4], false),
            comp("boundary", 0.2, [0.3, 0.3], [0.04, 0.04], true),
            comp("object", 0.1, [0.8, 0.1], [1e-3, 1e-3], true),
        ],
        fit: None,
    };
    let mut pts = Vec::new();
    let mut push = |x: [f64; 2], n: usize| {
        for _ in 0..n {
            pts.push(x);
        }
    };
    push([0.05, 0.02], 700);
    for (i, x) in [[0.2, 0.2], [0.3, 0.3], [0.4, 0.4], [0.3, 0.5]]
        .iter()
        .enumerate()
    {
        push(*x, 50 + i);
    }
    push([0.8, 0.1], 100);
    let hist = Histogram2D::from_points(&pts, [64, 64]);
    (model, hist)
}

fn chord() -> f64 {
    mean_chord([128, 128, 128], [1.0, 1.0, 1.0])
}

#[test]
fn mean_chord_is_cauchys_4v_over_s() {
    // Cube of edge a: 4a³ / 6a² = 2a/3; anisotropic spacing counts in the smallest spacing.
    assert!((mean_chord([30, 30, 30], [1.0; 3]) - 20.0).abs() < 1e-12);
    let c = mean_chord([10, 20, 40], [2.0, 1.0, 0.5]);
    // Extents 20 world units each, i.e. 40 units of the smallest spacing 0.5.
    assert!((c - 4.0 * 40.0f64.powi(3) / (6.0 * 40.0 * 40.0)).abs() < 1e-9);
    assert_eq!(mean_chord([0, 4, 4], [1.0; 3]), 0.0);
}

#[test]
fn weight_rule_is_the_papers() {
    let (mut m, h) = scene();
    for c in &mut m.components {
        c.opacity = 7.0;
    }
    apply_opacity_rule(&mut m, &h, chord(), OpacityRule::Weight);
    for c in &m.components {
        assert_eq!(c.opacity, c.weight);
    }
}

/// The fog that opacity = weight makes: the boundary's tail alone puts an optical depth of
/// several units on a typical ray through the air; the auto rule caps the visible ETFs'
/// depth over voxels they do not classify at D_haze in total.
#[test]
fn auto_rule_caps_the_haze_and_hits_the_own_depth() {
    let (mut m, h) = scene();
    let l = chord();
    let d = depth_per_opacity(&m, &h, l);
    // Before (opacity = weight): the boundary's leak depth over the air alone exceeds 1.
    let fog: f64 = m
        .components
        .iter()
        .zip(&d)
        .filter(|(c, _)| c.visible)
        .map(|(c, (_, leak))| c.opacity * leak)
        .sum();
    assert!(
        fog > 1.0,
        "opacity = weight is not foggy in this scene: {fog}"
    );
    apply_opacity_rule(&mut m, &h, l, OpacityRule::default());
    let n_vis = 2.0;
    let mut haze = 0.0;
    for (c, &(own, leak)) in m.components.iter().zip(&d) {
        assert!(c.opacity.is_finite() && c.opacity > 0.0 && c.opacity <= DEFAULT_MAX_OPACITY);
        // Neither bound is exceeded, and the binding one is met exactly.
        let own_d = c.opacity * own;
        let leak_d = c.opacity * leak;
        assert!(own_d <= DEFAULT_OWN_DEPTH * (1.0 + 1e-12));
        assert!(leak_d <= DEFAULT_HAZE_DEPTH / n_vis * (1.0 + 1e-12));
        let binding = (own_d - DEFAULT_OWN_DEPTH).abs() < 1e-9
            || (leak_d - DEFAULT_HAZE_DEPTH / n_vis).abs() < 1e-9
            || c.opacity == DEFAULT_MAX_OPACITY;
        assert!(binding, "{}: no bound is binding", c.name);
        if c.visible {
            haze += leak_d;
        }
    }
    assert!(haze <= DEFAULT_HAZE_DEPTH * (1.0 + 1e-12), "haze {haze}");
    // The broad boundary is limited by the haze, the compact object by its own depth.
    let (own_o, _) = d[2];
    assert!((m.components[2].opacity * own_o - DEFAULT_OWN_DEPTH).abs() < 1e-9);
    let (_, leak_b) = d[1];
    assert!((m.components[1].opacity * leak_b - DEFAULT_HAZE_DEPTH / n_vis).abs() < 1e-9);
    // And the air itself: the total extinction of the visible ETFs at the air's feature,
    // over a typical ray, is now below the haze budget (it was above 1 before).
    let air = [0.05, 0.02];
    let tau_air: f64 = m
        .components
        .iter()
        .filter(|c| c.visible)
        .map(|c| {
            let e = voxmix::tf::Etf::from_component(c).expect("fitted components make ETFs");
            e.extinction(air)
        })
        .sum();
    assert!(
        tau_air * l * 0.7 <= DEFAULT_HAZE_DEPTH,
        "air depth {}",
        tau_air * l * 0.7
    );
}

/// The own-depth rule scales with the box: twice the chord, half the opacity.
#[test]
fn auto_rule_scales_with_the_ray_length() {
    let (mut a, h) = scene();
    let mut b = a.clone();
    apply_opacity_rule(&mut a, &h, 50.0, OpacityRule::default());
    apply_opacity_rule(&mut b, &h, 100.0, OpacityRule::default());
    for (x, y) in a.components.iter().zip(&b.components) {
        if x.opacity < DEFAULT_MAX_OPACITY {
            assert!(
                (x.opacity / y.opacity - 2.0).abs() < 1e-9,
                "{} vs {}",
                x.opacity,
                y.opacity
            );
        }
    }
}

/// Degenerate input never yields NaN: an empty histogram or a zero-size box gives α_max.
#[test]
fn auto_rule_degenerate_inputs() {
    let (mut m, _) = scene();
    let empty = Histogram2D::new([16, 16]);
    apply_opacity_rule(&mut m, &empty, 100.0, OpacityRule::default());
    assert!(m
        .components
        .iter()
        .all(|c| c.opacity == DEFAULT_MAX_OPACITY));
    let (mut m, h) = scene();
    apply_opacity_rule(&mut m, &h, 0.0, OpacityRule::default());
    assert!(m
        .components
        .iter()
        .all(|c| c.opacity == DEFAULT_MAX_OPACITY));
}
