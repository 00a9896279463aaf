//! Measurement (run by hand, `--ignored`): coherent vs direct propagation of one user edit
//! made at step 0 of a labelled shells series, scored per step by balanced accuracy.
//!
//! The "user" edit is an oracle: at step 0 each shell gets the suggestive component that covers
//! it best, reshaped to that shell's feature mean and covariance; all other components are
//! hidden. The edit is then carried to every other step coherently (A = L_{t+1} L_t⁻¹) or
//! directly (A = I), and voxels are classified by their dominant visible ETF.
//!
//! VOXMIX_SHELLS=<voxmix-make-shells output> VOXMIX_MODELS=<series fit output>
//! cargo test --release --test series_propagation -- --ignored --nocapture

use std::path::Path;

use voxmix::explore::classify::{balanced_accuracy, classify, ClassifyParams, Dominance, NONE};
use voxmix::explore::propagate::{propagate_edits, Transfer};
use voxmix::features::compute_features_f64;
use voxmix::gmm::model::Model;
use voxmix::volume::{OpenOptions, VoxelData};

fn step_data(shells: &Path, t: usize, m: &Model) -> (Vec<[f32; 2]>, Vec<u8>) {
    let o = OpenOptions::default();
    let v = voxmix::volume::open(&shells.join(format!("shells_t{t:03}.nrrd")), &o).expect("step");
    let l = voxmix::volume::open(&shells.join(format!("labels_t{t:03}.nrrd")), &o).expect("labels");
    let VoxelData::U8(lab) = l.data else {
        panic!("labels are uint8")
    };
    let fs = &m.feature_space;
    let f = compute_features_f64(
        &v,
        Some((fs.value_range[0], fs.value_range[1])),
        Some(fs.gradient_max),
    )
    .expect("features")
    .data
    .iter()
    .map(|x| [x[0] as f32, x[1] as f32])
    .collect();
    (f, lab)
}

#[test]
#[ignore]
fn measure_coherent_vs_direct() {
    let shells = std::path::PathBuf::from(std::env::var("VOXMIX_SHELLS").expect("VOXMIX_SHELLS"));
    let models = std::path::PathBuf::from(std::env::var("VOXMIX_MODELS").expect("VOXMIX_MODELS"));
    let mut suggestive = Vec::new();
    while let Ok(m) = Model::load(&models.join(format!("step_{:03}.json", suggestive.len()))) {
        suggestive.push(m);
    }
    assert!(
        suggestive.len() > 1,
        "no step models in {}",
        models.display()
    );
    let (f0, l0) = step_data(&shells, 0, &suggestive[0]);
    let n_true = *l0.iter().max().expect("labels") as usize + 1;
    let mix = suggestive[0].mixture().expect("mixture");
    let k = mix.k();
    // Posterior mass of each component per true class at step 0.
    let mut mass = vec![vec![0.0f64; k]; n_true];
    let mut mom = vec![(0.0f64, [0.0f64; 2]); n_true];
    for (x, &c) in f0.iter().zip(&l0) {
        let p = [x[0] as f64, x[1] as f64];
        for (j, r) in mix.responsibilities(p).iter().enumerate() {
            mass[c as usize][j] += r;
        }
        mom[c as usize].0 += 1.0;
        mom[c as usize].1[0] += p[0];
        mom[c as usize].1[1] += p[1];
    }
    let means: Vec<[f64; 2]> = mom.iter().map(|(n, s)| [s[0] / n, s[1] / n]).collect();
    let mut cov = vec![[0.0f64; 3]; n_true];
    for (x, &c) in f0.iter().zip(&l0) {
        let d = [
            x[0] as f64 - means[c as usize][0],
            x[1] as f64 - means[c as usize][1],
        ];
        let n = mom[c as usize].0;
        cov[c as usize][0] += d[0] * d[0] / n;
        cov[c as usize][1] += d[0] * d[1] / n;
        cov[c as usize][2] += d[1] * d[1] / n;
    }
    let mut adjusted = suggestive[0].clone();
    for c in adjusted.components.iter_mut() {
        c.visible = false;
    }
    let mut used = vec![false; k];
    for c in 1..n_true {
        let j = (0..k)
            .filter(|&j| !used[j])
            .max_by(|&a, &b| mass[c][a].total_cmp(&mass[c][b]))
            .expect("k ≥ shells");
        used[j] = true;
        let comp = &mut adjusted.components[j];
        comp.mean = means[c];
        comp.covariance = [[cov[c][0] + 1e-8, cov[c][1]], [cov[c][1], cov[c][2] + 1e-8]];
        comp.visible = true;
        comp.opacity = 1.0;
    }
    let params = ClassifyParams {
        rule: Dominance::Extinction,
        min_extinction: 1e-3,
    };
    let mut sums = [0.0f64; 2];
    println!("step | coherent | direct");
    let props: Vec<Vec<Model>> = [Transfer::Coherent, Transfer::Direct]
        .iter()
        .map(|&m| propagate_edits(&suggestive, 0, &adjusted, m).expect("propagate"))
        .collect();
    for t in 0..suggestive.len() {
        let (f, l) = step_data(&shells, t, &suggestive[t]);
        let mut row = Vec::new();
        for (q, p) in props.iter().enumerate() {
            let pred: Vec<u32> = classify(&f, &p[t], &params)
                .expect("classify")
                .into_iter()
                .map(|x| if x == NONE { k as u32 } else { x })
                .collect();
            let ba = balanced_accuracy(&l, &pred, n_true, k + 1)
                .expect("ba")
                .value;
            sums[q] += ba;
            row.push(format!("{ba:.4}"));
        }
        println!("{t} | {}", row.join(" | "));
    }
    let n = suggestive.len() as f64;
    println!("mean | {:.4} | {:.4}", sums[0] / n, sums[1] / n);
}
