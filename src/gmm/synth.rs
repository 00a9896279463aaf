//! Seeded synthetic data for tests and benches: samples of a known [`Mixture`] (Box–Muller
//! normals from ChaCha8), and quantization to mimic integer volumes.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::gaussian::Mixture;

/// `n` samples of `mix` with their component labels, reproducible from `seed`.
pub fn sample_mixture(mix: &Mixture, n: usize, seed: u64) -> (Vec<[f64; 2]>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cum = Vec::with_capacity(mix.k());
    let mut acc = 0.0;
    for w in &mix.weights {
        acc += w;
        cum.push(acc);
    }
    let mut pts = Vec::with_capacity(n);
    let mut lab = Vec::with_capacity(n);
    for _ in 0..n {
        let u: f64 = rng.random::<f64>() * acc;
        let j = cum.iter().position(|&c| u < c).unwrap_or(mix.k() - 1);
        let [l11, l21, l22] = mix.comps[j].chol();
        let (z1, z2) = normal_pair(&mut rng);
        let m = mix.comps[j].mean;
        pts.push([m[0] + l11 * z1, m[1] + l21 * z1 + l22 * z2]);
        lab.push(j);
    }
    (pts, lab)
}

/// Two independent standard normals (Box–Muller).
pub fn normal_pair(rng: &mut impl Rng) -> (f64, f64) {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    let r = (-2.0 * u1.ln()).sqrt();
    let t = std::f64::consts::TAU * u2;
    (r * t.cos(), r * t.sin())
}

/// Clamps to [0, 1] and rounds each coordinate to `levels` evenly spaced values
/// (i/(levels−1)), like a min-max normalized integer volume.
pub fn quantize(points: &[[f64; 2]], levels: [u32; 2]) -> Vec<[f64; 2]> {
    points
        .iter()
        .map(|p| {
            let mut q = [0.0; 2];
            for d in 0..2 {
                let l = f64::from(levels[d].max(2) - 1);
                q[d] = (p[d].clamp(0.0, 1.0) * l).round() / l;
            }
            q
        })
        .collect()
}
