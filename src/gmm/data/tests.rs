//! Tests of the CPU EM kernels against their scalar definitions.
#![allow(clippy::unwrap_used)]

use super::super::gaussian::{Gaussian2, Mixture};
use super::kernels::*;
use super::pool::*;
use super::*;
use crate::features::Histogram2D;
use crate::gmm::synth::sample_mixture;

/// The dispatched kernels (AVX2+FMA where available) agree with the baseline build of
/// the same code to 1e-13 relative, so CI machines without AVX2 compute the same fits.
#[test]
fn dispatched_kernels_match_baseline() {
    let mix = Mixture::new(
        vec![0.6, 0.4],
        vec![
            Gaussian2::new([0.3, 0.3], [0.004, 0.001, 0.003]).unwrap(),
            Gaussian2::new([0.7, 0.6], [0.003, -0.001, 0.004]).unwrap(),
        ],
    )
    .unwrap();
    let (pts, _) = sample_mixture(&mix, 3001, 3);
    let x: Vec<f64> = pts.iter().map(|p| p[0]).collect();
    let y: Vec<f64> = pts.iter().map(|p| p[1]).collect();
    let w: Vec<f64> = (0..pts.len()).map(|i| 1.0 + (i % 3) as f64).collect();
    let c: Vec<f64> = (0..pts.len()).map(|i| 1e-5 * (i % 5) as f64).collect();
    let z = vec![0.0; pts.len()];
    let terms = Terms::of(&mix);
    let shifts = mix.means();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-13 * a.abs().max(b.abs()).max(1e-300);
    for grouped in [false, true] {
        let bl = Block {
            x: &x,
            y: &y,
            w: &w,
            c: grouped.then_some([&c[..], &z[..], &c[..]]),
        };
        let (mut a, mut b) = (SuffStats::zeros(2), SuffStats::zeros(2));
        estep_block(&terms, &shifts, &bl, None, &mut Scratch::default(), &mut a);
        estep_block_g::<false>(&terms, &shifts, &bl, None, &mut Scratch::default(), &mut b);
        assert!(close(a.loglik, b.loglik), "{} vs {}", a.loglik, b.loglik);
        for j in 0..2 {
            assert!(
                close(a.n[j], b.n[j]) && close(a.m[j][0], b.m[j][0]) && close(a.m[j][2], b.m[j][2])
            );
            assert!((a.s[j][0] - b.s[j][0]).abs() < 1e-12 * a.n[j]);
        }
        let (mut la, mut lb) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        logp_block(&terms, &bl, None, &mut Scratch::default(), &mut la);
        logp_block_g::<false>(&terms, &bl, None, &mut Scratch::default(), &mut lb);
        assert!(la
            .iter()
            .zip(&lb)
            .all(|(p, q)| (p - q).abs() < 1e-13 * p.abs().max(1.0)));
        let cand = Candidate {
            alpha: 0.2,
            comp: Gaussian2::isotropic([0.5, 0.5], 0.002).unwrap(),
        };
        let (mut ca, mut cb) = (SuffStats::zeros(1), SuffStats::zeros(1));
        candidate_block(&cand, &bl, &la, None, &mut Scratch::default(), &mut ca);
        candidate_block_g::<false>(&cand, &bl, &la, None, &mut Scratch::default(), &mut cb);
        assert!(
            close(ca.loglik, cb.loglik) && close(ca.n[0], cb.n[0]) && close(ca.m[0][1], cb.m[0][1])
        );
    }
}

/// A mixture of a broad, a tilted and a narrow component.
fn three_components() -> Mixture {
    Mixture::new(
        vec![0.5, 0.3, 0.2],
        vec![
            Gaussian2::new([0.3, 0.3], [0.02, 0.004, 0.02]).unwrap(),
            Gaussian2::new([0.7, 0.6], [0.01, -0.002, 0.02]).unwrap(),
            Gaussian2::new([0.5, 0.8], [0.001, 0.0, 0.001]).unwrap(),
        ],
    )
    .unwrap()
}

/// The threaded kernels give bit-identical statistics for 1, 2 and 3 workers, equal to
/// the serial block loop.
#[test]
fn threaded_blocks_are_deterministic() {
    let mix = three_components();
    let (pts, _) = sample_mixture(&mix, 200_000, 9);
    let mut h = Histogram2D::new([256, 256]);
    for p in &pts {
        h.add(*p, 1.0);
    }
    let gd = GroupedData::from_histogram(&h).unwrap();
    let nblk = gd.len().div_ceil(GBLOCK);
    assert!(nblk >= 4, "the test needs several blocks, has {nblk}");
    let terms = Terms::of(&mix);
    let shifts = mix.means();
    // Serial reference: the block loop in order.
    let mut want = SuffStats::zeros(3);
    let (mut sc, mut masks) = (Scratch::default(), Vec::new());
    for (b, (lo, hi)) in gd.blocks().enumerate() {
        let mut part = SuffStats::zeros(3);
        gd.component_masks(&terms, b, &mut masks);
        estep_block(
            &terms,
            &shifts,
            &gd.block(lo, hi),
            Some(&masks),
            &mut sc,
            &mut part,
        );
        want.add(&part);
    }
    for nt in 1..=3 {
        let mut parts = vec![SuffStats::zeros(3); nblk];
        let mut pool = Pool::new();
        par_blocks_with(nt, &mut parts, &mut pool, |b, sc, masks, part| {
            let (lo, hi) = (b * GBLOCK, ((b + 1) * GBLOCK).min(gd.len()));
            gd.component_masks(&terms, b, masks);
            estep_block(&terms, &shifts, &gd.block(lo, hi), Some(masks), sc, part);
        });
        let mut got = SuffStats::zeros(3);
        for p in &parts {
            got.add(p);
        }
        assert_eq!(got, want, "{nt} workers");
    }
    let mut g2 = gd.clone();
    let mut got = g2.accumulate(&mix, &shifts).unwrap();
    got.weight = 0.0;
    assert_eq!(got, want);
}

/// The points' log-likelihood (`set_fixed`) is bit-identical for 1, 2, 3 and 7 workers,
/// and equals the mixture's density summed in f64 point by point within 1e-12 relative.
#[test]
fn threaded_point_loglik_is_deterministic() {
    let mix = three_components();
    let (pts, _) = sample_mixture(&mix, 50_001, 5);
    let weights: Vec<f64> = (0..pts.len()).map(|i| 0.5 + (i % 7) as f64).collect();
    for w in [None, Some(weights.as_slice())] {
        let mut d = PointData::new(&pts, w).unwrap();
        assert!(d.len().div_ceil(points::BLOCK) >= 8, "several blocks");
        let want = d.loglik_with(&mix, 1);
        for nt in [2, 3, 7] {
            let got = d.loglik_with(&mix, nt);
            assert_eq!(
                got.to_bits(),
                want.to_bits(),
                "{nt} workers: {got} vs {want}"
            );
        }
        let (mut num, mut den) = (0.0, 0.0);
        for (i, p) in pts.iter().enumerate() {
            let wi = w.map_or(1.0, |w| w[i]);
            num += wi * mix.log_pdf(*p);
            den += wi;
        }
        let direct = num / den;
        assert!(
            ((want - direct) / direct).abs() <= 1e-12,
            "{want} vs direct {direct}"
        );
    }
}

/// Skipping sub-blocks by bounds gives the same statistics as evaluating everything.
#[test]
fn grouped_skipping_is_exact() {
    let narrow = |m: [f64; 2]| Gaussian2::new(m, [1e-4, 2e-5, 5e-5]).unwrap();
    let mix = Mixture::new(
        vec![0.5, 0.3, 0.2],
        vec![narrow([0.2, 0.2]), narrow([0.8, 0.3]), narrow([0.5, 0.8])],
    )
    .unwrap();
    let (pts, _) = sample_mixture(&mix, 60_000, 4);
    let mut h = Histogram2D::new([256, 256]);
    for p in &pts {
        h.add(*p, 1.0);
    }
    let mut gd = GroupedData::from_histogram(&h).unwrap();
    let terms = Terms::of(&mix);
    let shifts = mix.means();
    let mut masks = Vec::new();
    let mut skipped = 0;
    for b in 0..gd.len().div_ceil(GBLOCK) {
        gd.component_masks(&terms, b, &mut masks);
        skipped += masks.iter().map(|m| m.count_zeros()).sum::<u32>();
    }
    assert!(skipped > 64, "the test must exercise skipping");
    let got = gd.accumulate(&mix, &shifts).unwrap();
    let g2 = gd.clone();
    let all = Block {
        x: &g2.x,
        y: &g2.y,
        w: &g2.w,
        c: Some([&g2.cxx[..], &g2.cxy[..], &g2.cyy[..]]),
    };
    let mut want = SuffStats::zeros(3);
    estep_block_g::<false>(
        &terms,
        &shifts,
        &all,
        None,
        &mut Scratch::default(),
        &mut want,
    );
    let close = |a: f64, b: f64, s: f64| (a - b).abs() <= 1e-12 * s;
    assert!(close(got.loglik, want.loglik, want.loglik.abs()));
    for j in 0..3 {
        assert!(close(got.n[j], want.n[j], want.n[j]));
        for e in 0..2 {
            assert!(close(got.s[j][e], want.s[j][e], want.n[j]));
        }
        for e in 0..3 {
            assert!(close(
                got.m[j][e],
                want.m[j][e],
                want.m[j][0] + want.m[j][2]
            ));
        }
    }
    let mean = gd.set_fixed(&mix).unwrap();
    let mut lold = vec![0.0; gd.len()];
    logp_block_g::<false>(&terms, &all, None, &mut Scratch::default(), &mut lold);
    let lold_got = gd.lold.clone().unwrap();
    assert!(lold
        .iter()
        .zip(&lold_got)
        .all(|(a, b)| (a - b).abs() < 1e-12 * a.abs().max(1.0)));
    assert!(close(mean, dot(&lold, &g2.w) / g2.total, mean.abs()));
    let cands = [
        Candidate {
            alpha: 0.1,
            comp: narrow([0.21, 0.2]),
        },
        Candidate {
            alpha: 0.01,
            comp: Gaussian2::isotropic([0.9, 0.9], 1e-4).unwrap(),
        },
    ];
    let got = gd.accumulate_candidates(&cands).unwrap();
    for (c, g) in cands.iter().zip(&got) {
        let mut want = SuffStats::zeros(1);
        candidate_block_g::<false>(c, &all, &lold, None, &mut Scratch::default(), &mut want);
        assert!(
            close(g.loglik, want.loglik, want.loglik.abs()),
            "{} vs {}",
            g.loglik,
            want.loglik
        );
        assert!(close(g.n[0], want.n[0], want.n[0].max(1e-300)));
        assert!(close(g.m[0][0], want.m[0][0], want.m[0][0].max(1e-300)));
    }
}
