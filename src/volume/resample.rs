//! Resampling a volume to other dimensions (e.g. the benchmarks' size sweeps).

use super::{Volume, VoxelData};

/// Trilinear resampling of `v` to `dims` voxels over the same box: output voxel centres map
/// to input index space (`docs/formats.md`: values sit at voxel centres), clamped at the
/// faces. The result is float32 with the spacing that keeps the box extent.
pub fn resample(v: &Volume, dims: [usize; 3]) -> Volume {
    let [nx, ny, nz] = v.dims;
    let mut out = Vec::with_capacity(dims.iter().product());
    let at = |i: usize, j: usize, k: usize| v.value_f64(i + nx * (j + ny * k));
    let coord = |o: usize, n_out: usize, n_in: usize| {
        let c = ((o as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).clamp(0.0, (n_in - 1) as f64);
        let i0 = c.floor() as usize;
        let i1 = (i0 + 1).min(n_in - 1);
        (i0, i1, c - i0 as f64)
    };
    for k in 0..dims[2] {
        let (k0, k1, fz) = coord(k, dims[2], nz);
        for j in 0..dims[1] {
            let (j0, j1, fy) = coord(j, dims[1], ny);
            for i in 0..dims[0] {
                let (i0, i1, fx) = coord(i, dims[0], nx);
                let l = |a: f64, b: f64, t: f64| a + (b - a) * t;
                let c00 = l(at(i0, j0, k0), at(i1, j0, k0), fx);
                let c10 = l(at(i0, j1, k0), at(i1, j1, k0), fx);
                let c01 = l(at(i0, j0, k1), at(i1, j0, k1), fx);
                let c11 = l(at(i0, j1, k1), at(i1, j1, k1), fx);
                out.push(l(l(c00, c10, fy), l(c01, c11, fy), fz) as f32);
            }
        }
    }
    let ext = v.extent();
    Volume {
        dims,
        spacing: [
            ext[0] / dims[0] as f64,
            ext[1] / dims[1] as f64,
            ext[2] / dims[2] as f64,
        ],
        data: VoxelData::F32(out),
        source: format!(
            "{} resampled to {}x{}x{}",
            v.source, dims[0], dims[1], dims[2]
        ),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn ramp(dims: [usize; 3]) -> Volume {
        let n: usize = dims.iter().product();
        let data = (0..n)
            .map(|i| (i % dims[0]) as f32 * 2.0 + ((i / dims[0]) % dims[1]) as f32)
            .collect();
        Volume {
            dims,
            spacing: [1.0, 1.0, 2.0],
            data: VoxelData::F32(data),
            source: "ramp".into(),
        }
    }

    #[test]
    fn same_dims_is_the_identity() {
        let v = ramp([5, 4, 3]);
        let r = resample(&v, v.dims);
        assert_eq!(r.dims, v.dims);
        assert_eq!(r.spacing, v.spacing);
        for i in 0..v.len() {
            assert_eq!(r.value_f64(i), v.value_f64(i));
        }
    }

    #[test]
    fn a_linear_field_stays_linear_inside_and_the_box_is_kept() {
        let v = ramp([9, 5, 2]);
        let r = resample(&v, [3, 5, 4]);
        assert_eq!(r.extent(), v.extent());
        // Output x centres 0.5, 1.5, 2.5 of 3 map to input x = 1, 4, 7 (no clamping).
        for (i, x) in [1.0, 4.0, 7.0].iter().enumerate() {
            assert!(
                (r.value_f64(i) - 2.0 * x).abs() < 1e-5,
                "{i}: {}",
                r.value_f64(i)
            );
        }
    }
}
