//! Seeded synthetic volumes.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::volume::{Volume, VoxelData};

/// A float32 volume with voxel `i` (x-fastest index) set to `f(i)`, spacing 1.
pub fn from_fn(dims: [usize; 3], f: impl Fn(usize) -> f32) -> Volume {
    Volume {
        dims,
        spacing: [1.0; 3],
        data: VoxelData::F32((0..dims[0] * dims[1] * dims[2]).map(f).collect()),
        source: "test".into(),
    }
}

/// A uint16 volume: one Gaussian blob (peak 30000) at a seeded random centre plus uniform
/// noise in [0, 3000), rounded.
pub fn random_volume(dims: [usize; 3], spacing: [f64; 3], seed: u64) -> Volume {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = dims[0] * dims[1] * dims[2];
    let mut data = Vec::with_capacity(n);
    let c: [f64; 3] = [rng.random(), rng.random(), rng.random()];
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let p = [
                    i as f64 / dims[0] as f64,
                    j as f64 / dims[1] as f64,
                    k as f64 / dims[2] as f64,
                ];
                let r2: f64 = (0..3).map(|a| (p[a] - c[a]).powi(2)).sum();
                let v = 30000.0 * (-4.0 * r2).exp() + 3000.0 * rng.random::<f64>();
                data.push(v.round() as u16);
            }
        }
    }
    Volume {
        dims,
        spacing,
        data: VoxelData::U16(data),
        source: format!("random volume seed {seed}"),
    }
}

/// A float32 volume: the sum of three Gaussian blobs of heights 1, 2, 3 at seeded random
/// centres, sampled at the voxel centres.
pub fn blob_volume(dims: [usize; 3], spacing: [f64; 3], seed: u64) -> Volume {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centres: Vec<[f64; 3]> = (0..3)
        .map(|_| [rng.random(), rng.random(), rng.random()])
        .collect();
    let mut data = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let p = [
                    (i as f64 + 0.5) / dims[0] as f64,
                    (j as f64 + 0.5) / dims[1] as f64,
                    (k as f64 + 0.5) / dims[2] as f64,
                ];
                let mut v = 0.0;
                for (n, c) in centres.iter().enumerate() {
                    let r2: f64 = (0..3).map(|a| (p[a] - c[a]).powi(2)).sum();
                    v += (n as f64 + 1.0) * (-12.0 * r2).exp();
                }
                data.push(v as f32);
            }
        }
    }
    Volume {
        dims,
        spacing,
        data: VoxelData::F32(data),
        source: format!("blobs {seed}"),
    }
}

/// A uint8 volume with a flat background block (atoms: many voxels share (0, 0) and one
/// plateau level), a ramp and seeded noise.
pub fn atom_volume(dims: [usize; 3], seed: u64) -> Volume {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut data = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let v = if i < dims[0] / 3 {
                    0
                } else if k < dims[2] / 3 {
                    200
                } else {
                    (40 + (i + 2 * j) % 90 + (s % 7) as usize) as u8 as usize
                };
                data.push(v as u8);
            }
        }
    }
    Volume {
        dims,
        spacing: [1.0, 1.2, 0.9],
        data: VoxelData::U8(data),
        source: format!("atom volume seed {seed}"),
    }
}
