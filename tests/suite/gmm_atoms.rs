//! Atoms (exact feature vectors many voxels share) in grouped EM, over-relaxed EM, and
//! coarse-to-fine greedy EM: exactness of the split groups, the uint8 spike case where grouped
//! EM without atoms falls short of voxel EM, and the accelerated EM's fixed points.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use crate::support;

use support::models::{gaussian, histogram, truth4};
use voxmix::features::{find_atoms, Atom};
use voxmix::gmm::coarse::{coarse_levels, coarse_to_fine_greedy};
use voxmix::gmm::synth::{quantize, sample_mixture};
use voxmix::gmm::*;

fn blob() -> Mixture {
    Mixture::new(
        vec![0.6, 0.4],
        vec![
            gaussian([100.0 / 255.0, 0.007], [2e-5, 3e-6, 9e-6]),
            gaussian([0.5, 0.3], [0.02, 0.0, 0.02]),
        ],
    )
    .unwrap()
}

fn f32s(points: &[[f64; 2]]) -> Vec<[f32; 2]> {
    points.iter().map(|p| [p[0] as f32, p[1] as f32]).collect()
}

/// uint8-like data: a quantized blob plus a spike at (level, gradient 0) that shares its bin
/// with other vectors (so the bin's scatter hides it), as background zeros do in real volumes.
fn spiky(n: usize, seed: u64) -> (Vec<[f64; 2]>, [f64; 2]) {
    let (b, _) = sample_mixture(&blob(), n, seed);
    let mut pts: Vec<[f64; 2]> = quantize(&b, [256, 256])
        .into_iter()
        .map(|p| [f64::from(p[0] as f32), f64::from(p[1] as f32)])
        .collect();
    let spike = [f64::from((100.0f64 / 255.0) as f32), 0.0];
    // Bin (100, 0) at B = 256 also holds gradient 0.0035 ∈ [0, 1/256), which the blob
    // covers too, as on real uint8 volumes: the bin's scatter then hides the spike.
    let other = [spike[0], f64::from(0.0035f32)];
    pts.extend(std::iter::repeat_n(spike, n / 2));
    pts.extend(std::iter::repeat_n(other, n / 20));
    (pts, spike)
}

#[test]
fn find_atoms_counts_exactly_and_skips_lonely_vectors() {
    let (pts, spike) = spiky(20_000, 1);
    let p32 = f32s(&pts);
    let atoms = find_atoms(&p32, [256, 256], 100.0);
    let want = pts.iter().filter(|p| **p == spike).count() as f64;
    let a = atoms
        .iter()
        .find(|a| a.at == spike)
        .expect("the spike is an atom");
    assert_eq!(a.count, want);
    // Every atom's count is exact and at least the threshold; none is alone in its bin.
    let h = histogram(&pts, 256);
    for a in &atoms {
        let c = pts.iter().filter(|p| **p == a.at).count() as f64;
        assert_eq!(a.count, c, "{a:?}");
        assert!(a.count >= 100.0);
        assert!(
            a.count < h.count[h.bin_of(a.at)],
            "{a:?} is alone in its bin"
        );
    }
    // A bin holding one vector only yields no atom; a high threshold yields none.
    let lonely = vec![[0.5f32, 0.5f32]; 1000];
    assert!(find_atoms(&lonely, [64, 64], 2.0).is_empty());
    assert!(find_atoms(&p32, [256, 256], 1e9).is_empty());
    assert!(find_atoms(&[], [256, 256], 1.0).is_empty());
}

/// Asserts that every atom's count is the exact multiplicity of its vector in `points`;
/// returns the multiplicities by bit pattern.
fn assert_counts_exact(
    points: &[[f32; 2]],
    atoms: &[Atom],
) -> std::collections::HashMap<(u32, u32), f64> {
    let mut count: std::collections::HashMap<(u32, u32), f64> = Default::default();
    for p in points {
        *count.entry((p[0].to_bits(), p[1].to_bits())).or_default() += 1.0;
    }
    for a in atoms {
        let k = ((a.at[0] as f32).to_bits(), (a.at[1] as f32).to_bits());
        assert_eq!(a.count, count[&k], "{a:?}");
    }
    count
}

/// Over a million points the passes run on several threads; the merged summaries still give
/// exact counts and find every vector holding more than a quarter of its bin.
#[test]
fn find_atoms_threaded_counts_are_exact() {
    let (pts, spike) = spiky(20_000, 6);
    let mut big: Vec<[f32; 2]> = Vec::new();
    for _ in 0..60 {
        big.extend(f32s(&pts));
    }
    assert!(big.len() > 1 << 20, "two chunks at least");
    let atoms = find_atoms(&big, [256, 256], 1000.0);
    assert_counts_exact(&big, &atoms);
    assert!(
        atoms.iter().any(|a| a.at == spike),
        "the spike holds most of its bin"
    );
}

/// From `ATOM_SAMPLE_MIN` points on, the first pass reads a sample: counts stay exact (the
/// second pass reads everything), and every vector holding most of its bin is still found.
#[test]
fn find_atoms_sampled_first_pass_keeps_exact_counts() {
    use voxmix::features::histogram::{ATOM_SAMPLE_MIN, ATOM_SAMPLE_STRIDE};
    let (pts, spike) = spiky(20_000, 7);
    let one = f32s(&pts);
    let mut big: Vec<[f32; 2]> = Vec::with_capacity(ATOM_SAMPLE_MIN + one.len());
    while big.len() < ATOM_SAMPLE_MIN {
        big.extend_from_slice(&one);
    }
    assert!(big.len() >= ATOM_SAMPLE_MIN && ATOM_SAMPLE_STRIDE > 1);
    let atoms = find_atoms(&big, [256, 256], 1000.0);
    let count = assert_counts_exact(&big, &atoms);
    let spike_count = count[&((spike[0] as f32).to_bits(), (spike[1] as f32).to_bits())];
    assert!(
        atoms
            .iter()
            .any(|a| a.at == spike && a.count == spike_count),
        "the spike holds most of its bin"
    );
    // The same atoms as from the unsampled pass over one copy, scaled: the data repeat.
    let small = find_atoms(
        &one,
        [256, 256],
        1000.0 * one.len() as f64 / big.len() as f64,
    );
    for a in small
        .iter()
        .filter(|a| a.count >= 0.5 * (one.len() as f64) / 256.0)
    {
        assert!(
            atoms.iter().any(|b| b.at == a.at),
            "{a:?} found without sampling but not with it"
        );
    }
}

/// The remainder group equals the moments of the non-atom members computed directly.
#[test]
fn atom_groups_are_exact() {
    let (pts, spike) = spiky(20_000, 2);
    let other = [spike[0], f64::from(0.0035f32)];
    let h = histogram(&pts, 256);
    let b = h.bin_of(spike);
    assert_eq!(h.bin_of(other), b, "the test needs both vectors in one bin");
    let atoms = find_atoms(&f32s(&pts), [256, 256], 100.0);
    let in_bin: Vec<Atom> = atoms
        .iter()
        .copied()
        .filter(|a| h.bin_of(a.at) == b)
        .collect();
    assert_eq!(in_bin.len(), 2, "{atoms:?}");
    // Direct moments of the rest of the bin (here: the bin minus both atoms is empty, so
    // perturb: add a few scattered members).
    let mut pts2 = pts.clone();
    for i in 0..50 {
        pts2.push([spike[0] + 1e-4 * (i % 7) as f64, 2e-3 * (i % 3) as f64]);
    }
    let h2 = histogram(&pts2, 256);
    let atoms2 = find_atoms(&f32s(&pts2), [256, 256], 100.0);
    let gd = GroupedData::from_histogram_atoms(&h2, &atoms2).unwrap();
    let plain = GroupedData::from_histogram(&h2).unwrap();
    assert_eq!(gd.len(), plain.len() + atoms2.len());
    // Round trip through the group list.
    let again = GroupedData::from_groups(&gd.groups().collect::<Vec<_>>()).unwrap();
    assert_eq!(
        again.groups().collect::<Vec<_>>(),
        gd.groups().collect::<Vec<_>>()
    );
    assert!(atoms2.iter().all(|a| gd
        .groups()
        .any(|g| g.1 == a.at && g.0 == a.count && g.2 == [0.0; 3])));
    assert_eq!(gd.total_weight(), plain.total_weight());
    // Compare moments of the whole data through the grouped moments (means and covariances
    // of the groups must reproduce the data's).
    let m_atoms =
        data_moments(&mut GroupedData::from_histogram_atoms(&h2, &atoms2).unwrap()).unwrap();
    let m_pts = data_moments(&mut PointData::new(&pts2, None).unwrap()).unwrap();
    for e in 0..2 {
        assert!((m_atoms.mean[e] - m_pts.mean[e]).abs() < 1e-12);
    }
    for e in 0..3 {
        assert!(
            (m_atoms.cov[e] - m_pts.cov[e]).abs() < 1e-10 * m_pts.cov[0].max(m_pts.cov[2]),
            "{e}: {} vs {}",
            m_atoms.cov[e],
            m_pts.cov[e]
        );
    }
    // The bound with atoms is at least the plain bound for any mixture (groups only split).
    let mix = blob();
    let mut a = GroupedData::from_histogram_atoms(&h2, &atoms2).unwrap();
    let mut p = GroupedData::from_histogram(&h2).unwrap();
    let la = a.accumulate(&mix, &mix.means()).unwrap().loglik;
    let lp = p.accumulate(&mix, &mix.means()).unwrap().loglik;
    assert!(la >= lp - 1e-9 * lp.abs(), "{la} < {lp}");
    // Atoms that do not fit their bin (from other data) are ignored, not trusted.
    let bogus = [Atom {
        at: [0.99, 0.99],
        count: 1e6,
    }];
    let d = GroupedData::from_histogram_atoms(&h2, &bogus).unwrap();
    assert_eq!(d.len(), plain.len());
}

/// The stiff uint8 case: without atoms the spike's bin carries gradient
/// scatter, so grouped EM cannot collapse a component onto the spike as voxel EM can; with
/// atoms it does, gains the spike's density, and agrees with voxel EM started from its
/// result to 2e-3 nats/voxel.
#[test]
fn atoms_let_grouped_em_collapse_onto_a_uint8_spike() {
    let (pts, spike) = spiky(30_000, 3);
    let h = histogram(&pts, 256);
    let atoms = find_atoms(&f32s(&pts), [256, 256], 1e-3 * pts.len() as f64);
    let p = EmParams::new(3).check().unwrap();
    let run = |gd: &mut GroupedData| {
        let r = greedy_em(gd, GreedyTarget::K(3), &p, &mut no_progress).unwrap();
        // (On a component collapsed onto the spike the trace can dip by rounding, far inside
        // em::DECREASE_ASSERT.)
        let exact = exact_loglik_per_voxel(&pts, &r.fit.mixture).unwrap();
        assert!(exact >= r.fit.mean_loglik - 1e-9, "the bound is a bound");
        let v = em(
            &mut PointData::new(&pts, None).unwrap(),
            r.fit.mixture.clone(),
            &p,
            &mut no_progress,
        )
        .unwrap();
        let on_spike = r
            .fit
            .mixture
            .comps
            .iter()
            .position(|c| (c.mean[0] - spike[0]).abs() < 1e-6 && c.mean[1].abs() < 1e-6);
        (exact, v.mean_loglik - exact, on_spike, r)
    };
    let (ex0, _, _, r0) = run(&mut GroupedData::from_histogram(&h).unwrap());
    let (ex1, gap1, j, r1) = run(&mut GroupedData::from_histogram_atoms(&h, &atoms).unwrap());
    let floor = |r: &GreedyResult, j: usize| r.fit.mixture.comps[j].cov[2] < 2.0 * r.fit.reg_covar;
    // Without atoms no component reaches the reg floor along the gradient at the spike.
    assert!(
        !(0..3).any(|j| floor(&r0, j) && r0.fit.mixture.comps[j].mean[1].abs() < 1e-3),
        "{:?}",
        r0.fit.mixture
    );
    let j = j.expect("with atoms a component sits on the spike");
    assert!(floor(&r1, j), "{:?}", r1.fit.mixture.comps[j]);
    assert!(ex1 > ex0 + 0.5, "exact with atoms {ex1}, without {ex0}");
    assert!(gap1.abs() < 2e-3, "with atoms voxel EM gains {gap1}");
}

/// Over-relaxed EM: monotone trace, the same fixed point as plain EM, fewer iterations on a
/// slowly converging (overlapping) mixture.
#[test]
fn overrelaxed_em_matches_plain_em_in_fewer_iterations() {
    let truth = Mixture::new(
        vec![0.5, 0.5],
        vec![
            gaussian([0.45, 0.5], [0.004, 0.001, 0.003]),
            gaussian([0.55, 0.52], [0.003, -0.0005, 0.004]),
        ],
    )
    .unwrap();
    let (pts, _) = sample_mixture(&truth, 20_000, 4);
    let init = Mixture::new(
        vec![0.5, 0.5],
        vec![
            gaussian([0.3, 0.4], [0.01, 0.0, 0.01]),
            gaussian([0.7, 0.6], [0.01, 0.0, 0.01]),
        ],
    )
    .unwrap();
    let p = EmParams::new(2).tol(1e-10).max_iter(5000).check().unwrap();
    let mut d = PointData::new(&pts, None).unwrap();
    let plain = em(&mut d, init.clone(), &p, &mut no_progress).unwrap();
    let fast = em_overrelaxed(&mut d, init, &p, &mut no_progress).unwrap();
    assert!(plain.converged && fast.converged);
    assert_eq!(fast.decrease_warnings, 0);
    for w in fast.loglik_trace.windows(2) {
        assert!(w[1] >= w[0] - 1e-12 * w[0].abs(), "{} -> {}", w[0], w[1]);
    }
    assert!(
        (plain.mean_loglik - fast.mean_loglik).abs() < 1e-6,
        "{} vs {}",
        plain.mean_loglik,
        fast.mean_loglik
    );
    assert!(
        2 * fast.iterations < plain.iterations,
        "over-relaxed {} vs plain {} iterations",
        fast.iterations,
        plain.iterations
    );
}

/// Coarse-to-fine greedy EM without levels is greedy EM; with levels it reaches the same
/// quality (exact log-likelihood within 5e-3) on a smooth mixture.
#[test]
fn coarse_to_fine_greedy_matches_direct_greedy() {
    let truth = truth4();
    let (pts, _) = sample_mixture(&truth, 40_000, 5);
    let h = histogram(&pts, 256);
    let levels = coarse_levels(&h);
    assert_eq!(
        levels.iter().map(|l| l.bins[0]).collect::<Vec<_>>(),
        vec![128, 64]
    );
    assert!(coarse_levels(&histogram(&pts, 64)).is_empty());
    let p = EmParams::new(4).check().unwrap();
    let direct = greedy_em(
        &mut GroupedData::from_histogram(&h).unwrap(),
        GreedyTarget::K(4),
        &p,
        &mut no_progress,
    )
    .unwrap();
    let none = coarse_to_fine_greedy(
        &mut GroupedData::from_histogram(&h).unwrap(),
        &[],
        &[],
        GreedyTarget::K(4),
        &p,
        &mut |_| std::ops::ControlFlow::Continue(()),
    )
    .unwrap();
    assert_eq!(none.fit.mixture, direct.fit.mixture);
    let c2f = coarse_to_fine_greedy(
        &mut GroupedData::from_histogram(&h).unwrap(),
        &levels,
        &[],
        GreedyTarget::K(4),
        &p,
        &mut |_| std::ops::ControlFlow::Continue(()),
    )
    .unwrap();
    assert_eq!(c2f.fit.mixture.k(), 4);
    let ld = exact_loglik_per_voxel(&pts, &direct.fit.mixture).unwrap();
    let lc = exact_loglik_per_voxel(&pts, &c2f.fit.mixture).unwrap();
    assert!((ld - lc).abs() < 5e-3, "direct {ld} coarse-to-fine {lc}");
    assert!(c2f.fit.total_iterations >= c2f.fit.iterations);
}
