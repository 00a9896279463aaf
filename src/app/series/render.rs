//! `voxmix series render`: every step of a fitted series rendered with its model — the
//! suggestive ETFs, or a user's edit list made at one step and propagated to all others
//! coherently (`docs/series.md`; the paper's eqs. 15–17) or by direct transfer — plus a labelled contact sheet.
//!
//! Steps are streamed: one step's voxels and one feature image are resident at a time.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};

use crate::app::args::{VolumeArgs, XAxis};
use crate::app::common::{finish_gpu, gpu_context, Global};
use voxmix::explore::edits::{self, EditList};
use voxmix::explore::propagate::{propagate_edits, Transfer};
use voxmix::gmm::model::Model;
use voxmix::gpu::Format;
use voxmix::plot::Canvas;
use voxmix::render::camera::Camera;
use voxmix::render::gpu::RenderSettings;
use voxmix::render::image::FloatImage;
use voxmix::render::job::RenderJob;
use voxmix::series::Series;

/// How an edit travels to the other steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PropagateArg {
    /// A = L_{t+1} L_t⁻¹: the edit follows each component's change of shape.
    Coherent,
    /// A = I: the edited shape is copied, offsets kept.
    Direct,
}

/// `voxmix series render`.
#[derive(Args, Debug)]
pub struct SeriesRenderArgs {
    /// The series (as for `series fit`) and how to read raw steps.
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// The folder `voxmix series fit` wrote (index.json + step_NNN.json).
    #[arg(long, value_name = "MODELS_DIR")]
    pub models: PathBuf,
    /// An edit list made on step --at, propagated to every step.
    #[arg(long, value_name = "EDITS.json", requires = "at")]
    pub edits: Option<PathBuf>,
    /// The step the edits were made on.
    #[arg(long, value_name = "S")]
    pub at: Option<usize>,
    /// How edits travel to the other steps.
    #[arg(long, value_enum, default_value = "coherent")]
    pub propagate: PropagateArg,
    /// Camera file (`docs/camera.md`); default: looking along +z at the box centre.
    #[arg(long, value_name = "CAMERA.json")]
    pub camera: Option<PathBuf>,
    /// Image width.
    #[arg(long, default_value_t = 384)]
    pub width: u32,
    /// Image height.
    #[arg(long, default_value_t = 384)]
    pub height: u32,
    /// Sample step in units of the smallest spacing.
    #[arg(long, default_value_t = 0.5)]
    pub step: f64,
    /// Also write the propagated models (step_NNN.json) into FRAMES_DIR/models.
    #[arg(long)]
    pub write_models: bool,
    /// Output folder: frame_NNN.png and contact_sheet.png.
    #[arg(short, long, value_name = "FRAMES_DIR")]
    pub output: PathBuf,
}

/// A fitted series as `series fit` wrote it: the shared normalization (vmin, vmax, gmax) and
/// (step index, model) per step.
pub type FittedSeries = ((f64, f64, f64), Vec<(usize, Model)>);

/// Reads `index.json` of a models folder: the shared normalization and the step models.
///
/// # Errors
/// Missing or malformed files, named.
pub fn read_models(dir: &Path) -> Result<FittedSeries> {
    let idx = dir.join("index.json");
    let text =
        std::fs::read_to_string(&idx).with_context(|| format!("{}: cannot read", idx.display()))?;
    let j: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", idx.display()))?;
    let n = &j["normalization"];
    let get = |k: &str| {
        n[k].as_f64().with_context(|| {
            format!(
                "{}: field `normalization.{k}` missing or not a number",
                idx.display()
            )
        })
    };
    let norm = (get("vmin")?, get("vmax")?, get("gmax")?);
    let steps = j["steps"].as_array().with_context(|| {
        format!(
            "{}: field `steps` missing; was it written by `voxmix series fit`?",
            idx.display()
        )
    })?;
    let mut out = Vec::with_capacity(steps.len());
    for (i, s) in steps.iter().enumerate() {
        let t = s["step"]
            .as_u64()
            .with_context(|| format!("{}: `steps[{i}].step` missing", idx.display()))?
            as usize;
        let file = s["model"]
            .as_str()
            .with_context(|| format!("{}: `steps[{i}].model` missing", idx.display()))?;
        out.push((t, Model::load(&dir.join(file))?));
    }
    if out.is_empty() {
        bail!("{}: no steps", idx.display());
    }
    Ok((norm, out))
}

fn thumbnail(img: &FloatImage, w: usize) -> Canvas {
    let h = (img.height as usize * w / img.width as usize).max(1);
    let mut c = Canvas::new(w, h, [0, 0, 0]);
    for y in 0..h {
        for x in 0..w {
            let sx = x * img.width as usize / w;
            let sy = y * img.height as usize / h;
            let p = img.rgba[sy * img.width as usize + sx];
            c.px[y * w + x] = [
                (p[0].clamp(0.0, 1.0) * 255.0).round() as u8,
                (p[1].clamp(0.0, 1.0) * 255.0).round() as u8,
                (p[2].clamp(0.0, 1.0) * 255.0).round() as u8,
            ];
        }
    }
    c
}

/// Lays out labelled thumbnails in a grid.
pub fn contact_sheet(thumbs: &[(String, Canvas)], title: &str) -> Canvas {
    let cols = thumbs.len().clamp(1, 8);
    let rows = thumbs.len().div_ceil(cols).max(1);
    let (tw, th) = thumbs
        .first()
        .map(|t| (t.1.width, t.1.height))
        .unwrap_or((64, 64));
    let pad = 6;
    let label = 14;
    let top = 22;
    let mut c = Canvas::new(
        cols * (tw + pad) + pad,
        top + rows * (th + label + pad) + pad,
        [255, 255, 255],
    );
    c.text(pad as i64, 6, title, [0, 0, 0], 1);
    for (i, (name, t)) in thumbs.iter().enumerate() {
        let x0 = pad + (i % cols) * (tw + pad);
        let y0 = top + (i / cols) * (th + label + pad);
        for y in 0..t.height {
            for x in 0..t.width {
                c.put((x0 + x) as i64, (y0 + y) as i64, t.px[y * t.width + x]);
            }
        }
        c.text(x0 as i64, (y0 + th + 3) as i64, name, [0, 0, 0], 1);
    }
    c
}

/// `voxmix series render`.
///
/// # Errors
/// Any failure, with the file named.
pub(crate) fn run(cli: &Global, a: &SeriesRenderArgs) -> Result<()> {
    let (norm, steps) = read_models(&a.models)?;
    // The models' feature space: a flow quantity of each step's vector field for the x axis,
    // and for a two-variable series (docs/features.md#two-variable-spaces) the y series the
    // models name.
    let fs = &steps[0].1.feature_space;
    let opts = a.vol.options()?;
    let open = |name: &str| -> Result<Series> {
        Ok(match XAxis::parse(name)? {
            XAxis::Value => Series::open(&a.vol.volume, &opts)?,
            XAxis::Flow(q, field) => Series::open_flow(&a.vol.volume, &opts, q, field)?.0,
            XAxis::Other(spec) => Series::open(Path::new(&spec), &opts)
                .with_context(|| format!("the models' series value:{spec}"))?,
        })
    };
    let series = open(&fs.axes[0])?;
    let y_series = match fs.y_range {
        None => None,
        Some(_) => {
            let ys = open(&fs.axes[1])?;
            if ys.len() != series.len() {
                bail!(
                    "{} has {} steps and the models' y series {} has {}",
                    a.vol.volume.display(),
                    series.len(),
                    fs.axes[1],
                    ys.len()
                );
            }
            Some((ys, XAxis::parse(&fs.axes[1])?.scale()))
        }
    };
    let suggestive: Vec<Model> = steps.iter().map(|s| s.1.clone()).collect();
    let models = match (&a.edits, a.at) {
        (Some(e), Some(at)) => {
            let pos = steps
                .iter()
                .position(|s| s.0 == at)
                .with_context(|| format!("--at {at}: step not in {}", a.models.display()))?;
            let list = EditList::load(e)?;
            let (adjusted, _) = edits::apply(&suggestive[pos], &list)
                .with_context(|| format!("applying {} to step {at}", e.display()))?;
            let mode = match a.propagate {
                PropagateArg::Coherent => Transfer::Coherent,
                PropagateArg::Direct => Transfer::Direct,
            };
            propagate_edits(&suggestive, pos, &adjusted, mode)?
        }
        _ => suggestive,
    };
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("creating {}", a.output.display()))?;
    if a.write_models {
        let md = a.output.join("models");
        std::fs::create_dir_all(&md)?;
        for ((t, _), m) in steps.iter().zip(&models) {
            m.save(&md.join(format!("step_{t:03}.json")))?;
        }
    }
    let ctx = gpu_context(cli)?;
    let pb = indicatif::ProgressBar::new(steps.len() as u64);
    let mut thumbs = Vec::with_capacity(steps.len());
    let mut camera: Option<Camera> = match &a.camera {
        Some(p) => Some(Camera::load(p)?),
        None => None,
    };
    for ((t, _), m) in steps.iter().zip(&models) {
        if *t >= series.len() {
            bail!(
                "{}: step {t} is beyond the series' {} steps",
                a.models.display(),
                series.len()
            );
        }
        let vol = series.load(*t)?;
        let etfs = voxmix::tf::etfs_from_model(m)?;
        let mut job = match &y_series {
            None => RenderJob::new(&ctx, &vol, Format::Rg16Unorm, Some(norm))?,
            Some((ys, scale)) => {
                let yv = ys.load(*t)?;
                let n = m.feature_space.normalization();
                let f = voxmix::features::pair::compute_pair_f64(
                    &vol,
                    &yv,
                    Some((n.vmin, n.vmax)),
                    n.y_range,
                    *scale,
                )?;
                let texels = voxmix::features::pair::texels(&f);
                RenderJob::from_texels(&ctx, vol.dims, vol.spacing, &texels, Format::Rg16Unorm)?
            }
        };
        let cam = camera
            .get_or_insert_with(|| Camera::default_for_box(job.scene.extent, a.width, a.height))
            .clone();
        let mut st = RenderSettings::new(cam);
        st.step = a.step;
        let r = job.render(&etfs, &st);
        let (px, _) = r?;
        let mut img = FloatImage::new(st.camera.width, st.camera.height, [0.0; 4]);
        img.rgba = px;
        img.write_png(&a.output.join(format!("frame_{t:03}.png")), false)?;
        thumbs.push((format!("t={t}"), thumbnail(&img, 160)));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let title = match (&a.edits, a.at) {
        (Some(e), Some(at)) => format!(
            "{}: edits {} at step {at}, {:?} propagation",
            a.vol.volume.display(),
            e.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            a.propagate
        ),
        _ => format!("{}: suggestive ETFs", a.vol.volume.display()),
    };
    let sheet = contact_sheet(&thumbs, &title);
    let sp = a.output.join("contact_sheet.png");
    sheet
        .save_png(&sp)
        .with_context(|| format!("writing {}", sp.display()))?;
    finish_gpu(&ctx)?;
    println!(
        "{} frames -> {} (contact sheet {})",
        thumbs.len(),
        a.output.display(),
        sp.display()
    );
    Ok(())
}
