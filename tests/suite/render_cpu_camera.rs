//! Camera file parsing and validation, docs/camera.md ray generation, the default and orbit
//! cameras, and slab ray–box intersection.
#![allow(clippy::unwrap_used)] // tests may unwrap

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::render::camera::{intersect_box, Camera, CameraError, Projection};

const SPEC_EXAMPLE: &str = r#"{"projection": "perspective", "position": [128, 128, -300], "focal_point": [128, 128, 128],
 "view_up": [0, 1, 0], "view_angle_deg": 30, "width": 1024, "height": 768}"#;

fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
    (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
}

#[test]
fn spec_example_parses_with_the_spec_frame() {
    let c = Camera::from_json(SPEC_EXAMPLE, "example.json").unwrap();
    assert_eq!(c.projection, Projection::Perspective);
    let f = c.frame();
    assert!(close(f.forward, [0.0, 0.0, 1.0], 1e-15));
    assert!(
        close(f.right, [-1.0, 0.0, 0.0], 1e-15),
        "right = forward × up = −x: {:?}",
        f.right
    );
    assert!(close(f.up, [0.0, 1.0, 0.0], 1e-15));
    let back = Camera::from_json(&c.to_json(), "roundtrip").unwrap();
    assert_eq!(back, c);
}

#[test]
fn perspective_rays_follow_spec_formula() {
    let c = Camera::from_json(SPEC_EXAMPLE, "example.json").unwrap();
    let t = 15f64.to_radians().tan();
    let aspect = 1024.0 / 768.0;
    let fr = c.frame();
    for (u, v) in [(0u32, 0u32), (1023, 767), (511, 383), (100, 700)] {
        let ndc = [
            2.0 * (f64::from(u) + 0.5) / 1024.0 - 1.0,
            1.0 - 2.0 * (f64::from(v) + 0.5) / 768.0,
        ];
        let d: Vec<f64> = (0..3)
            .map(|i| fr.forward[i] + ndc[0] * t * aspect * fr.right[i] + ndc[1] * t * fr.up[i])
            .collect();
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let want = [d[0] / n, d[1] / n, d[2] / n];
        let r = c.ray(u, v);
        assert!(close(r.direction, want, 1e-15), "({u},{v})");
        assert_eq!(r.origin, c.position);
    }
    // The top edge of the image is exactly half the vertical view angle above forward.
    let top = c.ray_at(512.0, 0.0).direction;
    let angle = top[2].acos().to_degrees();
    assert!((angle - 15.0).abs() < 1e-12 && top[1] > 0.0, "{angle}");
    // Pixel (0, 0) is top-left: up is +y, and left is +x (right is −x).
    let d = c.ray(0, 0).direction;
    assert!(d[1] > 0.0 && d[0] > 0.0);
}

#[test]
fn orthographic_rays_follow_spec_formula() {
    let json = r#"{"projection": "orthographic", "position": [0, 0, 0], "focal_point": [1, 0, 0],
        "view_up": [0, 0, 1], "parallel_scale": 2.5, "width": 40, "height": 20}"#;
    let c = Camera::from_json(json, "o.json").unwrap();
    let fr = c.frame();
    assert!(close(fr.right, [0.0, -1.0, 0.0], 1e-15)); // x × z = −y
    for (u, v) in [(0u32, 0u32), (39, 19), (20, 10)] {
        let r = c.ray(u, v);
        assert_eq!(r.direction, [1.0, 0.0, 0.0]);
        let nx = 2.0 * (f64::from(u) + 0.5) / 40.0 - 1.0;
        let ny = 1.0 - 2.0 * (f64::from(v) + 0.5) / 20.0;
        let want = [0.0, -nx * 2.5 * 2.0, ny * 2.5];
        assert!(
            close(r.origin, want, 1e-14),
            "({u},{v}) {:?} vs {want:?}",
            r.origin
        );
    }
    // The image edges are ±parallel_scale vertically and ±parallel_scale·aspect horizontally.
    assert!(close(c.ray_at(20.0, 0.0).origin, [0.0, 0.0, 2.5], 1e-14));
    assert!(close(c.ray_at(40.0, 10.0).origin, [0.0, -5.0, 0.0], 1e-14));
}

fn field_error(json: &str) -> (String, String) {
    match Camera::from_json(json, "cam.json") {
        Err(CameraError::Invalid {
            field,
            message,
            path,
        }) => {
            assert_eq!(path, "cam.json");
            (field.to_string(), message)
        }
        other => panic!("expected an Invalid error, got {other:?}"),
    }
}

#[test]
fn validation_names_the_field() {
    let with = |k: &str, v: &str| {
        let mut base: serde_json::Value = serde_json::from_str(SPEC_EXAMPLE).unwrap();
        base[k] = serde_json::from_str(v).unwrap();
        base.to_string()
    };
    assert_eq!(field_error(&with("view_up", "[0, 0, 2]")).0, "view_up"); // parallel to forward
    assert_eq!(field_error(&with("view_up", "[0, 0, -1]")).0, "view_up"); // anti-parallel
    assert_eq!(field_error(&with("view_up", "[0, 0, 0]")).0, "view_up");
    assert_eq!(
        field_error(&with("focal_point", "[128, 128, -300]")).0,
        "focal_point"
    );
    assert_eq!(field_error(&with("width", "0")).0, "width");
    assert_eq!(field_error(&with("height", "0")).0, "height");
    for a in ["0", "180", "-5", "200"] {
        assert_eq!(
            field_error(&with("view_angle_deg", a)).0,
            "view_angle_deg",
            "angle {a}"
        );
    }
    assert!(field_error(&with("view_up", "[0, 0, 1]"))
        .1
        .contains("parallel"));
    let ortho = with("projection", "\"orthographic\"");
    assert_eq!(field_error(&ortho).0, "parallel_scale");
    let mut v: serde_json::Value = serde_json::from_str(&ortho).unwrap();
    v["parallel_scale"] = serde_json::json!(-1.0);
    assert_eq!(field_error(&v.to_string()).0, "parallel_scale");
    // Non-finite values can only come from code, not JSON.
    let mut c = Camera::from_json(SPEC_EXAMPLE, "x").unwrap();
    c.position[1] = f64::NAN;
    assert!(matches!(
        c.validated("x"),
        Err(CameraError::Invalid {
            field: "position",
            ..
        })
    ));
    // Unknown and missing fields are parse errors naming the field.
    let typo = SPEC_EXAMPLE.replace("view_angle_deg", "view_angle");
    let e = Camera::from_json(&typo, "cam.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("view_angle") && e.contains("cam.json"), "{e}");
    let missing = r#"{"projection": "perspective", "focal_point": [0,0,0], "view_up": [0,1,0], "width": 4, "height": 4}"#;
    let e = Camera::from_json(missing, "cam.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("position"), "{e}");
    let e = Camera::load(std::path::Path::new("/nonexistent/cam.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/cam.json"), "{e}");
    // view_angle_deg defaults to 30.
    let no_angle = r#"{"projection": "perspective", "position": [0,0,-5], "focal_point": [0,0,0], "view_up": [0,1,0], "width": 4, "height": 4}"#;
    assert_eq!(
        Camera::from_json(no_angle, "c").unwrap().view_angle_deg,
        30.0
    );
}

/// Projects world point p with a perspective camera to ndc.
fn project(c: &Camera, p: [f64; 3]) -> [f64; 2] {
    let fr = c.frame();
    let d = [
        p[0] - c.position[0],
        p[1] - c.position[1],
        p[2] - c.position[2],
    ];
    let z = d[0] * fr.forward[0] + d[1] * fr.forward[1] + d[2] * fr.forward[2];
    let x = d[0] * fr.right[0] + d[1] * fr.right[1] + d[2] * fr.right[2];
    let y = d[0] * fr.up[0] + d[1] * fr.up[1] + d[2] * fr.up[2];
    let t = (0.5 * c.view_angle_deg.to_radians()).tan();
    [x / (z * t * c.aspect()), y / (z * t)]
}

#[test]
fn default_camera_fills_eighty_percent() {
    for (extent, w, h) in [
        ([256.0, 256.0, 256.0], 512, 512),
        ([100.0, 40.0, 300.0], 640, 480),
        ([400.0, 50.0, 10.0], 300, 300),
    ] {
        let c = Camera::default_for_box(extent, w, h)
            .validated("default")
            .unwrap();
        assert_eq!(
            c.focal_point,
            [extent[0] / 2.0, extent[1] / 2.0, extent[2] / 2.0]
        );
        assert!(close(c.frame().forward, [0.0, 0.0, 1.0], 1e-15));
        assert!(c.position[2] < 0.0, "outside the box on the −z side");
        let mut max_x = 0.0f64;
        let mut max_y = 0.0f64;
        for k in 0..8 {
            let p = [0, 1, 2].map(|i| if k >> i & 1 == 1 { extent[i] } else { 0.0 });
            let n = project(&c, p);
            max_x = max_x.max(n[0].abs());
            max_y = max_y.max(n[1].abs());
        }
        // The tighter of the two directions is exactly 80%, the other within it.
        let fill = max_x.max(max_y);
        assert!(
            (fill - 0.8).abs() < 1e-12,
            "{extent:?}: fill x {max_x} y {max_y}"
        );
    }
}

#[test]
fn orbit_rotates_about_view_up_through_the_focal_point() {
    let c = Camera::default_for_box([10.0, 20.0, 30.0], 64, 64);
    let d = c.focal_point[2] - c.position[2];
    let orbit = c.orbit(4);
    assert_eq!(orbit.len(), 4);
    assert!(close(orbit[0].position, c.position, 1e-12));
    // 90° about +y (right hand): (0, 0, −d) → (−d, 0, 0).
    assert!(
        close(
            orbit[1].position,
            [c.focal_point[0] - d, c.focal_point[1], c.focal_point[2]],
            1e-12
        ),
        "{:?}",
        orbit[1].position
    );
    assert!(close(
        orbit[2].position,
        [c.focal_point[0], c.focal_point[1], c.focal_point[2] + d],
        1e-12
    ));
    for o in &orbit {
        let r = [0, 1, 2].map(|i| o.position[i] - o.focal_point[i]);
        assert!(((r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt() - d).abs() < 1e-12);
        o.clone().validated("orbit").unwrap();
    }
    assert!(c.orbit(0).is_empty());
}

#[test]
fn slab_intersection_agrees_with_point_sampling() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (lo, hi) = ([0.0, 0.0, 0.0], [3.0, 2.0, 1.0]);
    let inside = |p: [f64; 3]| (0..3).all(|i| p[i] >= lo[i] - 1e-9 && p[i] <= hi[i] + 1e-9);
    let mut hits = 0;
    for n in 0..5000 {
        let o = [0, 1, 2].map(|_| rng.random_range(-2.0..4.0));
        let mut d = [0, 1, 2].map(|_| rng.random_range(-1.0..1.0));
        // Zero out components on a third of the rays (one or two axes).
        if n % 3 == 0 {
            d[n % 2] = 0.0;
        }
        if n % 9 == 0 {
            d[2] = 0.0;
        }
        let at = |t: f64| [0, 1, 2].map(|i| o[i] + t * d[i]);
        match intersect_box(o, d, lo, hi) {
            Some((t0, t1)) => {
                hits += 1;
                assert!(t0 >= 0.0 && t1 > t0 && t0.is_finite() && t1.is_finite());
                for k in 1..10 {
                    assert!(inside(at(t0 + (t1 - t0) * k as f64 / 10.0)));
                }
                assert!(!inside(at(t1 + 1e-6 * (1.0 + t1))) || d == [0.0; 3]);
            }
            None => {
                for k in 0..200 {
                    let p = at(k as f64 * 0.05);
                    // Strictly inside points would contradict a miss.
                    assert!(
                        !(0..3).all(|i| p[i] > lo[i] + 1e-9 && p[i] < hi[i] - 1e-9),
                        "missed {o:?} {d:?}"
                    );
                }
            }
        }
    }
    assert!(hits > 500, "{hits}");
}
