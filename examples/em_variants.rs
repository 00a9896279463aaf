//! Development harness for the GPU EM pass (`glsl/gmm/estep.comp`): times the built-in pass
//! (`GpuEmData::pass`) against alternative SPIR-V builds of the same interface, interleaved in
//! one run so that machine load affects them alike, and checks their statistics agree.
//!
//! `cargo run --release --example em_variants -- VOLUME K[,K..] PASSES [WORKGROUPS] [A.spv ...]`
//! (variants must keep estep.comp's bindings, push constants and spec constants).

use std::time::Instant;

use anyhow::{Context as _, Result};
use voxmix::features::gpu::{compute_features_gpu, FeatureOptions};
use voxmix::gmm::gpu::{GpuEmData, PassComponent, PassStats};
use voxmix::gmm::{self, EmParams, GreedyTarget, GroupedData};
use voxmix::gpu::{
    Bind, BindingKind, BufferDesc, Context, Format, GpuOptions, ImageDesc, ImageUsage,
    PipelineDesc, SpecValue,
};

/// CPU time of all threads of this process (ns): on lavapipe the "GPU" is this process's
/// threads, and CPU time is far less disturbed by other load on a shared machine than wall time.
fn cpu_ns() -> f64 {
    let mut t = 0.0;
    if let Ok(rd) = std::fs::read_dir("/proc/self/task") {
        for e in rd.flatten() {
            if let Ok(s) = std::fs::read_to_string(e.path().join("schedstat")) {
                t += s
                    .split_whitespace()
                    .next()
                    .and_then(|x| x.parse::<f64>().ok())
                    .unwrap_or(0.0);
            }
        }
    }
    t
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = std::path::PathBuf::from(args.get(1).context("VOLUME")?);
    let ks: Vec<usize> = args
        .get(2)
        .context("K list")?
        .split(',')
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let passes: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(3);
    let wg: u32 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(256);
    let spvs: Vec<(String, Vec<u8>)> = args[5.min(args.len())..]
        .iter()
        .map(|p| Ok((p.clone(), std::fs::read(p)?)))
        .collect::<Result<_>>()?;
    // EMV_SLOTS_PER_GROUP: partial slots per workgroup written by the variants (1: one per
    // workgroup as estep.comp; 64: one per invocation).
    let slots: u32 = wg
        * std::env::var("EMV_SLOTS_PER_GROUP")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(1u32);
    let ctx = Context::new(&GpuOptions {
        validation: false,
        device_index: None,
    })?;
    let vol = voxmix::volume::open(&path, &Default::default())?;
    let f = compute_features_gpu(
        &ctx,
        &vol,
        &FeatureOptions {
            keep_features: true,
            bins: Some([256, 256]),
            ..Default::default()
        },
    )?;
    let mut em = GpuEmData::from_features(&ctx, &f, wg)?;
    // EMV_IMAGE=fill.spv: variants read the pairs of voxels from 4096-wide rgba32f 2D images
    // (binding 0 a storage image) filled from the feature chunks by that shader.
    let mut images = Vec::new();
    if let Some(fill) = std::env::var_os("EMV_IMAGE") {
        let spv = std::fs::read(fill)?;
        let fp = ctx.create_pipeline(&PipelineDesc {
            name: "fill",
            spirv: &spv,
            bindings: &[BindingKind::StorageBuffer, BindingKind::StorageImage],
            push_constant_bytes: 8,
            spec: &[],
        })?;
        for c in &f.chunks {
            let np = (c.voxels / 2) as u32;
            let img = ctx.create_image(
                ImageDesc {
                    extent: [4096, np.div_ceil(4096).max(1), 1],
                    format: Format::Rgba32Float,
                    usage: ImageUsage::Storage,
                },
                "pairs",
            )?;
            let mut r = ctx.begin()?;
            r.dispatch(
                &fp,
                &[Bind::Buffer(&c.buffer), Bind::StorageImage(&img)],
                bytemuck::cast_slice(&[np, 12u32]),
                [256, 1, 1],
            )?;
            r.submit()?;
            images.push(img);
        }
    }
    let n = em.len();
    let sg = ctx.info().subgroup_size.max(1);
    let partials = ctx.create_buffer(
        BufferDesc::gpu_only(4 * 193 * slots as u64 * f.chunks.len() as u64),
        "partials",
    )?;
    let mut params_buf = ctx.create_buffer(BufferDesc::gpu_only(32 * 32), "params")?;
    for &k in &ks {
        let p = EmParams::new(k).tol(1e-5).max_iter(300).check()?;
        let mut gd = GroupedData::from_histogram(f.histogram.as_ref().context("hist")?)?;
        let r = gmm::greedy_em(&mut gd, GreedyTarget::K(k), &p, &mut gmm::no_progress)?;
        let mix = r.fit.mixture;
        let comps = PassComponent::from_mixture(&mix);
        // Variants take the built-in pass's component records (log₂ units, see estep.comp)
        // and return the log-likelihood in log₂ units as it does.
        // EMV_OLD_LAYOUT: records and log-likelihood in nats as before commit 65ae7f9
        // ({log_norm, μ, ·, P}), to time the old shader (`git show ba4d2a2:glsl/gmm/estep.comp`).
        let old = std::env::var_os("EMV_OLD_LAYOUT").is_some();
        let mut rec: Vec<f32> = Vec::new();
        let l2e = if old { 1.0 } else { std::f64::consts::LOG2_E };
        for c in &comps {
            let [a, b, d] = c.cov;
            let det = a * d - b * b;
            let ln = c.weight.ln() - (2.0 * std::f64::consts::PI).ln() - 0.5 * det.ln();
            rec.extend_from_slice(&[(l2e * ln) as f32, c.mean[0] as f32, c.mean[1] as f32, 0.0]);
            if old {
                rec.extend_from_slice(&[
                    (d / det) as f32,
                    (-b / det) as f32,
                    (a / det) as f32,
                    0.0,
                ]);
            } else {
                rec.extend_from_slice(&[
                    (-0.5 * l2e * d / det) as f32,
                    (l2e * b / det) as f32,
                    (-0.5 * l2e * a / det) as f32,
                    0.0,
                ]);
            }
        }
        ctx.write_buffer(&mut params_buf, 0, bytemuck::cast_slice(&rec))?;
        let pipes = spvs
            .iter()
            .map(|(name, spv)| {
                ctx.create_pipeline(&PipelineDesc {
                    name,
                    spirv: spv,
                    bindings: &[
                        if images.is_empty() {
                            BindingKind::StorageBuffer
                        } else {
                            BindingKind::StorageImage
                        },
                        BindingKind::StorageBuffer,
                        BindingKind::StorageBuffer,
                        BindingKind::StorageBuffer,
                    ],
                    push_constant_bytes: 8,
                    spec: &[
                        (0, SpecValue::U32(64)),
                        (1, SpecValue::U32(k as u32)),
                        (2, SpecValue::U32(64u32.div_ceil(sg).max(8))),
                        (3, SpecValue::U32(0)),
                    ],
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut times = vec![(0.0f64, 0.0f64, f64::INFINITY); 1 + pipes.len()];
        let mut cpu = vec![f64::INFINITY; 1 + pipes.len()];
        let mut refst: Option<PassStats> = None;
        let mut refst_done = false;
        let mut continue_variants = false;
        let mut worst = vec![0.0f64; pipes.len()];
        for _ in 0..passes {
            let t = Instant::now();
            let c0 = cpu_ns();
            let before = em.timings.total_ms();
            // EMV_SKIP_BUILTIN: profile the variants alone (the reference pass runs once).
            if refst_done && std::env::var_os("EMV_SKIP_BUILTIN").is_some() {
                continue_variants = true;
            }
            let st = if continue_variants {
                refst.clone().context("reference")?
            } else {
                em.pass(&comps)?
            };
            refst_done = true;
            let g = em.timings.total_ms() - before;
            let w = t.elapsed().as_secs_f64() * 1e3;
            times[0].0 += g;
            times[0].1 += w;
            times[0].2 = times[0].2.min(g);
            cpu[0] = cpu[0].min((cpu_ns() - c0) * 1e-6);
            refst = Some(st);
            for (vi, pl) in pipes.iter().enumerate() {
                let t = Instant::now();
                let c0 = cpu_ns();
                let mut r = ctx.begin()?;
                r.begin_pass("variant");
                for (di, c) in f.chunks.iter().enumerate() {
                    let push = [c.voxels as u32, di as u32 * slots];
                    r.dispatch(
                        pl,
                        &[
                            match images.get(di) {
                                Some(i) => Bind::StorageImage(i),
                                None => Bind::Buffer(&c.buffer),
                            },
                            Bind::Buffer(&params_buf),
                            Bind::Range(&params_buf, 0, 32 * k as u64),
                            Bind::Buffer(&partials),
                        ],
                        bytemuck::cast_slice(&push),
                        [wg, 1, 1],
                    )?;
                }
                r.end_pass();
                let tm = r.submit()?;
                let stats = 6 * k + 1;
                let bytes = ctx.read_buffer(
                    &partials,
                    0,
                    4 * (stats as u64) * slots as u64 * f.chunks.len() as u64,
                )?;
                let vals: &[f32] = bytemuck::cast_slice(&bytes);
                let mut sums = vec![0.0f64; stats];
                for slot in vals.chunks_exact(stats) {
                    for (a, v) in sums.iter_mut().zip(slot) {
                        *a += *v as f64;
                    }
                }
                let w = t.elapsed().as_secs_f64() * 1e3;
                cpu[vi + 1] = cpu[vi + 1].min((cpu_ns() - c0) * 1e-6);
                let g = tm.total_ms();
                times[vi + 1].0 += g;
                times[vi + 1].1 += w;
                times[vi + 1].2 = times[vi + 1].2.min(g);
                if let Some(rs) = &refst {
                    let ll = sums[6 * k] * if old { 1.0 } else { std::f64::consts::LN_2 };
                    let mut e = ((ll - rs.loglik) / n as f64).abs();
                    for j in 0..k {
                        let o = 6 * j;
                        let rv = [
                            rs.n[j], rs.s[j][0], rs.s[j][1], rs.m[j][0], rs.m[j][1], rs.m[j][2],
                        ];
                        for a in 0..6 {
                            e = e.max(((sums[o + a] - rv[a]) / n as f64).abs());
                        }
                    }
                    worst[vi] = worst[vi].max(e);
                }
            }
        }
        if std::env::var_os("EMV_TRAP").is_some() {
            // Development aid: stop under a debugger with the JIT code of every pipeline alive.
            // SAFETY: a breakpoint trap; without a debugger attached the process ends.
            unsafe { std::arch::asm!("int3") };
        }
        let base = cpu[0];
        println!("k={k} n={n} wg={wg}");
        for (i, (g, w, mn)) in times.iter().enumerate() {
            let name = if i == 0 { "builtin" } else { &spvs[i - 1].0 };
            let err = if i == 0 { 0.0 } else { worst[i - 1] };
            println!(
                "  {name:24} GPU {:7.2} ms (min {:7.2})  wall {:7.2} ms  CPU min {:7.2} ms (x{:5.2})  {:.3e} vox·comp/s by GPU min  maxdiff {err:.1e}",
                g / passes as f64,
                mn,
                w / passes as f64,
                cpu[i],
                base / cpu[i],
                n as f64 * k as f64 / (mn * 1e-3)
            );
        }
        drop(pipes);
    }
    drop(images);
    Ok(())
}
