//! Time series: opening (folder, glob, natural order, mismatches, 4D), the shared
//! normalization, incremental vs individual fits on a tiny shells series, the CLI end to end,
//! and `series score` (the measurement itself: `tools/series-shells`).
#![allow(clippy::unwrap_used)]

use crate::support;

use support::volumes::from_fn;

use voxmix::features::compute_features_f64;
use voxmix::fitting::Method;
use voxmix::gmm::model::Model;
use voxmix::gmm::{EmParams, Mixture};
use voxmix::series::synth::{shells_step, write_nrrd, ShellsSpec};
use voxmix::series::{
    fit_series, glob_match, natural_cmp, shared_normalization, Init, Series, SeriesFitOptions,
};
use voxmix::volume::{OpenOptions, Volume, VoxelData};

#[test]
fn names_and_patterns() {
    let mut v = vec![
        "s_t10.nrrd",
        "s_t2.nrrd",
        "s_t002b.nrrd",
        "s_t1.nrrd",
        "a.nrrd",
    ];
    v.sort_by(|a, b| natural_cmp(a, b));
    assert_eq!(
        v,
        [
            "a.nrrd",
            "s_t1.nrrd",
            "s_t2.nrrd",
            "s_t002b.nrrd",
            "s_t10.nrrd"
        ]
    );
    assert!(glob_match("gs_v_t*.raw", "gs_v_t003.raw"));
    assert!(!glob_match("gs_v_t*.raw", "gs_u_t003.raw"));
    assert!(glob_match("*", ""));
    assert!(glob_match("a?c*", "abcdef"));
    assert!(!glob_match("a?c", "ac"));
    assert!(glob_match("*a*b", "xxaxxab"));
    assert!(!glob_match("*a*b", "xxaxxa"));
}

#[test]
fn open_folder_glob_and_mismatch() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for t in [0usize, 1, 2, 10] {
        let v = from_fn([4, 3, 2], |i| (i + t) as f32);
        write_nrrd(&d.join(format!("s_t{t}.nrrd")), &v, t % 2 == 0).unwrap();
    }
    std::fs::write(d.join("notes.txt"), "not a volume").unwrap();
    let o = OpenOptions::default();
    let s = Series::open(d, &o).unwrap();
    assert_eq!(s.len(), 4);
    assert!(s.step_name(3).ends_with("s_t10.nrrd"), "{}", s.step_name(3));
    assert_eq!(s.dims(), [4, 3, 2]);
    let g = Series::open(&d.join("s_t?.nrrd"), &o).unwrap();
    assert_eq!(g.len(), 3);
    assert_eq!(g.load(2).unwrap().value_f64(0), 2.0);
    assert!(Series::open(&d.join("x*.nrrd"), &o).is_err());
    // Other dims: the error names the offending file.
    write_nrrd(
        &d.join("s_t11.nrrd"),
        &from_fn([4, 3, 3], |i| i as f32),
        true,
    )
    .unwrap();
    let e = Series::open(d, &o).err().unwrap().to_string();
    assert!(e.contains("s_t11.nrrd") && e.contains("4×3×3"), "{e}");
    // Other type.
    std::fs::remove_file(d.join("s_t11.nrrd")).unwrap();
    let u8v = Volume {
        data: VoxelData::U8(vec![1; 24]),
        ..from_fn([4, 3, 2], |_| 0.0)
    };
    write_nrrd(&d.join("s_t12.nrrd"), &u8v, false).unwrap();
    let e = Series::open(d, &o).err().unwrap().to_string();
    assert!(e.contains("s_t12.nrrd") && e.contains("uint8"), "{e}");
}

#[test]
fn open_4d_nrrd() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("four.nrrd");
    let mut b =
        b"NRRD0004\ntype: float\ndimension: 4\nsizes: 3 2 2 5\nendian: little\nencoding: raw\n\n"
            .to_vec();
    for i in 0..60 {
        b.extend_from_slice(&(i as f32).to_le_bytes());
    }
    std::fs::write(&p, b).unwrap();
    let s = Series::open(&p, &OpenOptions::default()).unwrap();
    assert_eq!(s.len(), 5);
    assert_eq!(s.load(3).unwrap().value_f64(0), 36.0);
    assert!(s.step_name(3).ends_with("four.nrrd[3]"));
}

#[test]
fn shared_normalization_is_over_all_steps() {
    // Step 1 has the steepest gradient, step 2 the largest value, step 0 the smallest.
    let d = [9, 8, 7];
    let steps = vec![
        from_fn(d, |i| -1.0 + (i % 9) as f32 * 0.1),
        from_fn(d, |i| if i % 9 < 4 { 0.0 } else { 2.0 }),
        from_fn(d, |i| 3.0 + ((i / 9) % 8) as f32 * 0.01),
    ];
    let s = Series::from_volumes(steps.clone()).unwrap();
    let mut calls = 0;
    let n = shared_normalization(&s, None, &mut |_, _| calls += 1).unwrap();
    assert_eq!(calls, 6);
    assert_eq!((n.vmin, n.vmax), (-1.0, (3.0f32 + 7.0f32 * 0.01) as f64));
    let gmax = steps
        .iter()
        .map(|v| {
            compute_features_f64(v, Some((n.vmin, n.vmax)), None)
                .unwrap()
                .norm
                .gmax
        })
        .fold(0.0f64, f64::max);
    assert!((n.gmax - gmax).abs() < 1e-15);
    // Step 1's steepest jump: 2/range over a central difference of 2 → 1/range... per unit.
    let want = (2.0 / (n.vmax - n.vmin)) / 2.0;
    assert!((n.gmax - want).abs() < 1e-6, "{} vs {want}", n.gmax);
    let c = Series::from_volumes(vec![from_fn(d, |_| 1.0), from_fn(d, |_| 1.0)]).unwrap();
    let e = shared_normalization(&c, None, &mut |_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("constant"), "{e}");
}

/// Balanced accuracy of labelling voxel features by the dominant component, with the best
/// assignment of components to labels (brute force over all labels^k maps, k ≤ 6; several
/// components may share a label, e.g. a shell's interior and its boundary arc). Private
/// helper, to be replaced by the exploration module's classification.
fn balanced_accuracy(features: &[[f64; 2]], labels: &[u8], mix: &Mixture) -> f64 {
    let nl = labels.iter().map(|&l| l as usize).max().unwrap() + 1;
    let k = mix.k();
    assert!(k <= 6);
    // conf[c][l]: voxels of label l whose dominant component is c.
    let mut conf = vec![vec![0usize; nl]; k];
    for (x, &l) in features.iter().zip(labels) {
        let r = mix.responsibilities(*x);
        let c = (0..k)
            .max_by(|&a, &b| r[a].partial_cmp(&r[b]).unwrap())
            .unwrap();
        conf[c][l as usize] += 1;
    }
    let totals: Vec<usize> = (0..nl).map(|l| (0..k).map(|c| conf[c][l]).sum()).collect();
    let present = totals.iter().filter(|&&t| t > 0).count() as f64;
    let mut best = 0.0f64;
    for code in 0..nl.pow(k as u32) {
        let mut acc = 0.0;
        let mut rest = code;
        for c in 0..k {
            let l = rest % nl;
            rest /= nl;
            if totals[l] > 0 {
                acc += conf[c][l] as f64 / totals[l] as f64;
            }
        }
        best = best.max(acc / present);
    }
    best
}

fn opts(k: usize, individual: bool, compare: bool, n: usize) -> SeriesFitOptions {
    SeriesFitOptions {
        interval: 0..n,
        start: 0,
        init: Init::K(k),
        individual,
        compare,
        memory: 1.0,
        method: Method::Histogram,
        bins: [64, 64],
        params: EmParams::new(k).tol(1e-6).check().unwrap(),
        workgroups: 64,
        gap_threshold: 0.1,
        axes: ["value".into(), "gradient_magnitude".into()],
    }
}

/// The GPU path of a series fit (features, histograms and EM passes on Vulkan, validation on)
/// agrees with the f64 CPU path step by step: the same log-likelihood per voxel within 1e-4
/// nats, the same component identities (means within 1e-3 in normalized units), for
/// histogram and voxel EM.
#[test]
fn gpu_series_fit_matches_cpu() {
    let ctx = support::gpu();
    let mut spec = ShellsSpec::new(24, 4, 3);
    spec.width = 0.8;
    let s = Series::from_volumes((0..4).map(|t| shells_step(&spec, t).0).collect()).unwrap();
    for method in [Method::Histogram, Method::Voxels] {
        let mut o = opts(4, false, false, 4);
        o.method = method;
        let run = |c| {
            fit_series(&s, c, &o, None, &mut |_| {}, &mut |_| {
                std::ops::ControlFlow::Continue(())
            })
            .unwrap()
        };
        let (g, c) = (run(Some(&ctx)), run(None));
        assert!((g.norm.gmax - c.norm.gmax).abs() <= 1e-6 * c.norm.gmax);
        for (a, b) in g.steps.iter().zip(&c.steps) {
            let d = (a.loglik - b.loglik).abs();
            eprintln!(
                "{method:?} step {}: GPU {:.6} CPU {:.6} |Δ| {d:.2e}",
                a.step, a.loglik, b.loglik
            );
            assert!(d < 1e-4, "{method:?} step {}: {d}", a.step);
            for (x, y) in a.model.components.iter().zip(&b.model.components) {
                assert_eq!(x.name, y.name);
                for i in 0..2 {
                    assert!(
                        (x.mean[i] - y.mean[i]).abs() < 1e-3,
                        "{method:?} {}: {x:?} vs {y:?}",
                        x.name
                    );
                }
            }
        }
    }
    support::assert_clean(&ctx);
}

#[test]
fn incremental_and_individual_on_tiny_shells() {
    let mut spec = ShellsSpec::new(32, 4, 1);
    spec.width = 0.5;
    let steps: Vec<(Volume, Volume)> = (0..4)
        .map(|t| {
            let (v, l, _) = shells_step(&spec, t);
            (v, l)
        })
        .collect();
    let s = Series::from_volumes(steps.iter().map(|x| x.0.clone()).collect()).unwrap();
    let inc = fit_series(
        &s,
        None,
        &opts(6, false, true, 4),
        None,
        &mut |_| {},
        &mut |_| std::ops::ControlFlow::Continue(()),
    )
    .unwrap();
    assert_eq!(inc.steps.len(), 4);
    let ind = fit_series(
        &s,
        None,
        &opts(6, true, false, 4),
        Some(inc.norm),
        &mut |_| {},
        &mut |_| std::ops::ControlFlow::Continue(()),
    )
    .unwrap();
    for (t, (a, b)) in inc.steps.iter().zip(&ind.steps).enumerate() {
        assert_eq!(a.step, t);
        assert!(a.loglik.is_finite() && b.loglik.is_finite());
        assert_eq!(a.model.components.len(), 6);
        assert_eq!(a.mass.len(), 6);
        let e: f64 = a.mass.iter().sum();
        assert!((e - 32768.0).abs() < 1e-6 * 32768.0, "Σ E = {e}");
        // The comparison fit is the individual fit.
        let i = a.individual.as_ref().unwrap();
        assert!((i.loglik - b.loglik).abs() < 1e-9);
        assert_eq!(
            a.model.feature_space.value_range,
            [inc.norm.vmin, inc.norm.vmax]
        );
        if t > 0 {
            assert_eq!(a.from, Some(t - 1));
            // Component identity: component j's mean value stays within 0.1 of step t−1's.
            let prev = &inc.steps[t - 1].model.components;
            for (c, p) in a.model.components.iter().zip(prev) {
                assert!(
                    (c.mean[0] - p.mean[0]).abs() < 0.1,
                    "step {t}: {:?} vs {:?}",
                    c.mean,
                    p.mean
                );
            }
        }
        // Both classify the shells well on this easy series.
        let f: Vec<[f64; 2]> = compute_features_f64(
            &steps[t].0,
            Some((inc.norm.vmin, inc.norm.vmax)),
            Some(inc.norm.gmax),
        )
        .unwrap()
        .data;
        let VoxelData::U8(lab) = &steps[t].1.data else {
            panic!()
        };
        let ba = balanced_accuracy(&f, lab, &a.model.mixture().unwrap());
        let bi = balanced_accuracy(&f, lab, &b.model.mixture().unwrap());
        eprintln!(
            "step {t}: BA incremental {ba:.4} individual {bi:.4} ll {:.4} {:.4}",
            a.loglik, b.loglik
        );
        assert!(ba > 0.8, "step {t}: incremental balanced accuracy {ba}");
    }
    // The start step of an incremental run with -k is the individual fit.
    assert!((inc.steps[0].loglik - ind.steps[0].loglik).abs() < 1e-9);
    // A threshold of −∞ makes every compared step a boundary; +∞ none.
    let mut o = opts(6, false, true, 4);
    o.interval = 1..3;
    o.start = 2;
    o.gap_threshold = f64::NEG_INFINITY;
    let r = fit_series(&s, None, &o, Some(inc.norm), &mut |_| {}, &mut |_| {
        std::ops::ControlFlow::Continue(())
    })
    .unwrap();
    assert_eq!(r.steps.iter().map(|x| x.step).collect::<Vec<_>>(), [1, 2]);
    assert_eq!(r.steps[0].from, Some(2));
    assert_eq!(r.boundaries, [1, 2]);
    o.start = 3;
    assert!(fit_series(&s, None, &o, None, &mut |_| {}, &mut |_| {
        std::ops::ControlFlow::Continue(())
    })
    .is_err());
}

#[test]
fn cli_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let gen = std::process::Command::new(env!("CARGO_BIN_EXE_voxmix-make-shells"))
        .args(["--size", "16", "--steps", "3", "--seed", "2", "-o"])
        .arg(d.join("shells"))
        .output()
        .unwrap();
    assert!(
        gen.status.success(),
        "{}",
        String::from_utf8_lossy(&gen.stderr)
    );
    assert!(d.join("shells/series.json").is_file());
    assert!(d.join("shells/labels_t002.nrrd").is_file());
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_voxmix"))
        .args(["--device", "cpu", "series", "fit"])
        .arg(d.join("shells/shells_t*.nrrd"))
        .args(["-k", "4", "--compare", "--bins", "64", "-o"])
        .arg(d.join("models"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let idx: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("models/index.json")).unwrap()).unwrap();
    assert_eq!(idx["method"], "incremental");
    assert_eq!(idx["steps"].as_array().unwrap().len(), 3);
    assert!(idx["steps"][2]["individual"]["loglik"].is_f64());
    assert!(idx["sources"][2]
        .as_str()
        .unwrap()
        .ends_with("shells_t002.nrrd"));
    let m = Model::load(&d.join("models/step_002.json")).unwrap();
    assert_eq!(m.components.len(), 4);
    assert_eq!(m.fit.unwrap().method, "incremental-em");
    // Bad input: a clear error, no index.
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_voxmix"))
        .args(["--device", "cpu", "series", "fit"])
        .arg(d.join("shells/shells_t*.nrrd"))
        .args(["-k", "4", "--interval", "1..9", "-o"])
        .arg(d.join("bad"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--interval"));
    assert!(!d.join("bad/index.json").exists());
    // Rendering every step (lavapipe, validation on) with an edit propagated from step 1,
    // coherently and directly: frames, contact sheet, and the propagated models differ.
    std::fs::write(
        d.join("edits.json"),
        r#"{"format":"voxmix-edits","version":1,"edits":[{"op":"translate","component":"c1","delta":[0.02,0.01]},{"op":"scale","component":"c1","factors":[1.5,0.8]}]}"#,
    )
    .unwrap();
    for mode in ["coherent", "direct"] {
        let r = std::process::Command::new(env!("CARGO_BIN_EXE_voxmix"))
            .args(["--validation", "series", "render"])
            .arg(d.join("shells/shells_t*.nrrd"))
            .arg("--models")
            .arg(d.join("models"))
            .arg("--edits")
            .arg(d.join("edits.json"))
            .args([
                "--at",
                "1",
                "--propagate",
                mode,
                "--width",
                "32",
                "--height",
                "24",
                "--write-models",
                "-o",
            ])
            .arg(d.join(mode))
            .output()
            .unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        assert!(d.join(mode).join("contact_sheet.png").is_file());
        assert!(d.join(mode).join("frame_002.png").is_file());
    }
    let c = Model::load(&d.join("coherent/models/step_002.json")).unwrap();
    let e = Model::load(&d.join("direct/models/step_002.json")).unwrap();
    let at1 = Model::load(&d.join("coherent/models/step_001.json")).unwrap();
    let d1 = Model::load(&d.join("direct/models/step_001.json")).unwrap();
    // At the edited step both modes hold the same edit; elsewhere they may differ.
    assert_eq!(at1.components[1].mean, d1.components[1].mean);
    assert!(c.components.iter().all(|x| x.covariance[0][0] > 0.0));
    assert!(e.components.iter().all(|x| x.covariance[0][0] > 0.0));
    // `series score` reproduces the library's balanced accuracy of every step's model.
    let score = std::process::Command::new(env!("CARGO_BIN_EXE_voxmix"))
        .args(["series", "score"])
        .arg(d.join("shells/shells_t*.nrrd"))
        .arg("--labels")
        .arg(d.join("shells/labels_t*.nrrd"))
        .arg("--models")
        .arg(d.join("models"))
        .arg(d.join("coherent/models"))
        .args(["--include-hidden", "--matching", "many-to-one", "--json"])
        .arg(d.join("score.json"))
        .output()
        .unwrap();
    assert!(
        score.status.success(),
        "{}",
        String::from_utf8_lossy(&score.stderr)
    );
    assert!(String::from_utf8_lossy(&score.stdout).contains("| mean |"));
    let sj: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("score.json")).unwrap()).unwrap();
    for t in 0..3 {
        let o = voxmix::volume::OpenOptions::default();
        let v = voxmix::volume::open(&d.join(format!("shells/shells_t{t:03}.nrrd")), &o).unwrap();
        let l = voxmix::volume::open(&d.join(format!("shells/labels_t{t:03}.nrrd")), &o).unwrap();
        let VoxelData::U8(lab) = &l.data else {
            panic!()
        };
        let mut m = Model::load(&d.join(format!("models/step_{t:03}.json"))).unwrap();
        m.components.iter_mut().for_each(|c| c.visible = true);
        let fs = &m.feature_space;
        let f: Vec<[f32; 2]> = compute_features_f64(
            &v,
            Some((fs.value_range[0], fs.value_range[1])),
            Some(fs.gradient_max),
        )
        .unwrap()
        .data
        .iter()
        .map(|x| [x[0] as f32, x[1] as f32])
        .collect();
        let params = voxmix::explore::classify::ClassifyParams {
            rule: voxmix::explore::classify::Dominance::Posterior,
            min_extinction: 0.0,
        };
        let pred = voxmix::explore::classify::classify(&f, &m, &params).unwrap();
        let n_true = *lab.iter().max().unwrap() as usize + 1;
        let want = voxmix::explore::classify::balanced_accuracy_many_to_one(lab, &pred, n_true, 4)
            .unwrap()
            .value;
        let got = sj["steps"][t]["balanced_accuracy"][0].as_f64().unwrap();
        assert!((got - want).abs() < 1e-12, "step {t}: {got} vs {want}");
        assert!(sj["steps"][t]["balanced_accuracy"][1].as_f64().unwrap() > 0.0);
    }
    // Labels that do not match the series: a clear error naming --labels.
    std::fs::create_dir(d.join("lab2")).unwrap();
    for t in 0..2 {
        let name = format!("labels_t{t:03}.nrrd");
        std::fs::copy(d.join("shells").join(&name), d.join("lab2").join(&name)).unwrap();
    }
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_voxmix"))
        .args(["series", "score"])
        .arg(d.join("shells/shells_t*.nrrd"))
        .arg("--labels")
        .arg(d.join("lab2"))
        .arg("--models")
        .arg(d.join("models"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let msg = String::from_utf8_lossy(&bad.stderr);
    assert!(msg.contains("--labels") && msg.contains("2 steps"), "{msg}");
}
