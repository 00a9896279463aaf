//! Flags shared by several commands, declared once and flattened into each: how to read a
//! volume ([`VolumeArgs`], [`RawArgs`]), EM settings ([`EmArgs`]), histogram bins.

use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};

use voxmix::features::flow::gpu::flow_quantity_gpu;
use voxmix::features::flow::{FlowQuantity, VectorField};
use voxmix::fitting::Method;
use voxmix::gmm::{EmParams, RegCovar};
use voxmix::volume::{self, Endian, InvalidPolicy, OpenOptions, RawSpec, Volume};

/// How to read a volume: the file, the raw layout of headerless files, a field, a memory cap.
#[derive(Args, Debug, Clone, Default)]
pub struct VolumeArgs {
    /// The volume: .nrrd/.nhdr, .nii/.nii.gz (NIfTI-1/2), .mhd/.mha, .vtk, DICOM (a folder
    /// of slices or a multi-frame .dcm), or raw (.raw, .raw.gz).
    pub volume: PathBuf,
    #[command(flatten)]
    pub raw: RawArgs,
    /// Field to read from multi-field files (VTK SCALARS name).
    #[arg(long)]
    pub field: Option<String>,
    /// Most memory a load may use, in MiB (default: 3/4 of RAM).
    #[arg(long, value_name = "MiB")]
    pub max_memory: Option<u64>,
    /// DICOM folder with several series: the SeriesInstanceUID to read.
    #[arg(long, value_name = "UID")]
    pub series_uid: Option<String>,
    #[command(flatten)]
    pub invalid: InvalidArgs,
}

/// What to do with missing voxels: NaN/Inf voxels and voxels outside a mask volume.
#[derive(Args, Debug, Clone, Default)]
pub struct InvalidArgs {
    /// NaN/Inf voxels: `mask` leaves them out of the normalization, histogram, fit and
    /// log-likelihood and renders them transparent; `error` refuses the file.
    #[arg(long, value_enum, default_value = "mask")]
    pub invalid: InvalidArg,
    /// Mask volume on the same grid (non-zero = inside): voxels outside are left out like
    /// NaN voxels. A series uses one mask for every step.
    #[arg(long, value_name = "FILE")]
    pub mask: Option<PathBuf>,
}

/// `--invalid` values.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum InvalidArg {
    /// Leave NaN/Inf voxels out (missing voxels).
    #[default]
    Mask,
    /// Refuse files holding NaN/Inf voxels.
    Error,
}

impl InvalidArgs {
    /// Sets the policy and mask of `o`. The library's own default is
    /// [`InvalidPolicy::Error`]; the command line passes its `mask` default explicitly.
    pub fn apply(&self, o: &mut OpenOptions) {
        o.invalid = match self.invalid {
            InvalidArg::Mask => InvalidPolicy::Mask,
            InvalidArg::Error => InvalidPolicy::Error,
        };
        o.mask.clone_from(&self.mask);
    }
}

/// The layout of headerless (raw) volumes, and a spacing override for any volume.
#[derive(Args, Debug, Clone, Default)]
pub struct RawArgs {
    /// Raw layout: dims as X,Y,Z (or XxYxZ).
    #[arg(long, value_name = "X,Y,Z")]
    pub dims: Option<String>,
    /// Raw voxel type: uint8 int8 uint16 int16 uint32 int32 float32 float64.
    #[arg(long = "type", value_name = "TYPE")]
    pub voxel_type: Option<String>,
    /// Raw byte order: little or big (default little for 1-byte types).
    #[arg(long, value_name = "little|big")]
    pub endian: Option<String>,
    /// Raw header bytes to skip.
    #[arg(long, default_value_t = 0)]
    pub header_bytes: u64,
    /// Override the spacing: X,Y,Z (or one number for isotropic).
    #[arg(long, value_name = "X,Y,Z")]
    pub spacing: Option<String>,
}

/// EM data choice on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Every voxel.
    Voxels,
    /// Histogram bins with exact within-bin moments (fast on any volume size).
    Histogram,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Voxels => Method::Voxels,
            MethodArg::Histogram => Method::Histogram,
        }
    }
}

/// EM settings shared by `fit` and `series fit`.
#[derive(Args, Debug, Clone)]
pub struct EmArgs {
    /// Data EM runs on.
    #[arg(long, value_enum, default_value = "histogram")]
    pub method: MethodArg,
    /// Histogram bins: B or BXxBY.
    #[arg(long, default_value = "256")]
    pub bins: String,
    /// Random seed (k-means++ fallback and re-seeding of greedy EM).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Absolute covariance regularization in normalized feature units², a floor on every
    /// covariance eigenvalue (default: 1e-6 × the trace of the data covariance).
    #[arg(long, value_name = "R")]
    pub reg_covar: Option<f64>,
    /// Convergence tolerance on the mean log-likelihood per voxel (nats).
    #[arg(long, default_value_t = 1e-5)]
    pub tol: f64,
    /// Maximum EM iterations per EM run.
    #[arg(long, default_value_t = 500)]
    pub max_iter: usize,
    /// Most workgroups of one GPU EM dispatch: each dispatch takes as many as its data fill,
    /// up to this cap and the device limit.
    #[arg(long, default_value_t = 256)]
    pub workgroups: u32,
}

impl EmArgs {
    /// EM parameters for `k` components from the flags (validated later by `check`).
    pub fn params(&self, k: usize) -> EmParams {
        let mut p = EmParams::new(k.max(1))
            .tol(self.tol)
            .max_iter(self.max_iter)
            .seed(self.seed);
        if let Some(r) = self.reg_covar {
            p = p.reg_covar(RegCovar::Absolute(r));
        }
        p
    }

    /// The histogram bins.
    ///
    /// # Errors
    /// Malformed `--bins`.
    pub fn bins(&self) -> Result<[usize; 2]> {
        parse_bins(&self.bins)
    }
}

/// Histogram bins from `B` or `BXxBY`.
///
/// # Errors
/// Malformed text or counts outside 1..=4096.
pub fn parse_bins(s: &str) -> Result<[usize; 2]> {
    let parts: Vec<&str> = s.split(['x', 'X', ',']).collect();
    let v: Vec<usize> = parts
        .iter()
        .map(|p| p.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            anyhow::anyhow!("--bins: expected B or BXxBY (e.g. 256 or 128x64), got `{s}`")
        })?;
    let b = match v.as_slice() {
        [b] => [*b, *b],
        [x, y] => [*x, *y],
        _ => bail!("--bins: expected B or BXxBY, got `{s}`"),
    };
    if b.iter().any(|&x| x == 0 || x > 4096) {
        bail!("--bins: each count must be in 1..=4096, got `{s}`");
    }
    Ok(b)
}

impl VolumeArgs {
    /// Reader options from the flags.
    ///
    /// # Errors
    /// Malformed flag values.
    pub fn options(&self) -> Result<OpenOptions> {
        let mut o = self.raw.options()?;
        if let Some(m) = self.max_memory {
            o.max_bytes = m.saturating_mul(1 << 20);
        }
        o.field.clone_from(&self.field);
        o.series_uid.clone_from(&self.series_uid);
        self.invalid.apply(&mut o);
        Ok(o)
    }

    /// Opens the volume.
    ///
    /// # Errors
    /// Reader errors (which name the file and field).
    pub fn open(&self) -> Result<Volume> {
        let o = self.options()?;
        Ok(volume::open(&self.volume, &o)?)
    }
}

impl RawArgs {
    /// Reader options with the raw layout and spacing from the flags.
    ///
    /// # Errors
    /// Malformed flag values, or an incomplete raw layout.
    pub fn options(&self) -> Result<OpenOptions> {
        let mut o = OpenOptions::default();
        if let Some(s) = &self.spacing {
            o.spacing = Some(volume::parse_spacing_arg(s).with_context(|| {
                format!("--spacing: expected three positive numbers like 0.8,0.8,1.5 (or one), got `{s}`")
            })?);
        }
        match (&self.dims, &self.voxel_type) {
            (Some(d), Some(t)) => {
                let dims = volume::parse_dims_arg(d).with_context(|| {
                    format!("--dims: expected three positive integers like 64,64,93, got `{d}`")
                })?;
                let ty = volume::parse_voxel_type(t).with_context(|| {
                    format!("--type: unknown voxel type `{t}`; use uint8, int8, uint16, int16, uint32, int32, float32 or float64")
                })?;
                let endian = match &self.endian {
                    Some(e) => volume::parse_endian(e)
                        .with_context(|| format!("--endian: expected little or big, got `{e}`"))?,
                    None if ty.size() == 1 => Endian::Little,
                    None => bail!(
                        "--endian: a {}-byte voxel type needs --endian little or big",
                        ty.size()
                    ),
                };
                let mut spec = RawSpec::new(dims, ty, endian);
                spec.header_bytes = self.header_bytes;
                if let Some(s) = o.spacing {
                    spec.spacing = s;
                }
                o.raw = Some(spec);
            }
            (None, None) => {}
            _ => {
                bail!("raw volumes need both --dims and --type (and --endian for multi-byte types)")
            }
        }
        Ok(o)
    }
}

/// The axes of the feature space (docs/features.md#axis-specifications).
#[derive(Args, Debug, Clone, Default)]
pub struct AxisArgs {
    /// The x axis: `value` (the volume's values, the default), `value:SRC` (the values of
    /// another file on the same grid, or of the input's field SRC, e.g. a VTK `SCALARS`
    /// name), or a quantity of a 3-vector field of the input (legacy VTK `VECTORS`):
    /// `magnitude`, `vorticity`, `q-criterion` or `lambda2`, optionally naming the field
    /// (`q-criterion:velocity`). With `--model`, the model's axis is used unless given.
    #[arg(long = "x", value_name = "SPEC")]
    pub x: Option<String>,
    /// The y axis: `gradient` (the gradient magnitude of the x axis's quantity, the
    /// default), or any x SPEC for a two-variable space (`--y value:B.nii.gz`,
    /// `--y magnitude:velocity`). With `--model`, the model's axis is used unless given.
    #[arg(long = "y", value_name = "SPEC")]
    pub y: Option<String>,
}

/// A scalar quantity on the input's grid: an axis of a feature space.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum XAxis {
    /// The volume's own values.
    Value,
    /// The values of another file on the same grid, or of a named field of the input (the
    /// source as given: an existing file's path, else a field name).
    Other(String),
    /// A quantity of a vector field of the input: the quantity and the field (`None`: the
    /// file's first `VECTORS`).
    Flow(FlowQuantity, Option<String>),
}

/// The y axis of a feature space.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum YAxis {
    /// The gradient magnitude of the x axis's quantity.
    Gradient,
    /// A second quantity: a two-variable space.
    Of(XAxis),
}

/// The model file's name of the gradient axis.
const GRADIENT_NAME: &str = "gradient_magnitude";

impl XAxis {
    /// Parses a SPEC (`flag` names the flag in messages).
    ///
    /// # Errors
    /// Unknown quantities.
    pub fn parse_for(s: &str, flag: &str) -> Result<XAxis> {
        let (q, src) = match s.split_once(':') {
            Some((q, f)) => (q.trim(), Some(f.trim()).filter(|f| !f.is_empty())),
            None => (s.trim(), None),
        };
        if q == "value" {
            return Ok(match src {
                None => XAxis::Value,
                Some(f) => XAxis::Other(f.to_string()),
            });
        }
        let Some(fq) = FlowQuantity::from_name(q) else {
            bail!(
                "{flag}: unknown quantity `{q}`; use value, value:FILE, {}{}",
                FlowQuantity::ALL
                    .iter()
                    .map(|q| q.name())
                    .collect::<Vec<_>>()
                    .join(", "),
                if flag == "--y" { " or gradient" } else { "" }
            );
        };
        Ok(XAxis::Flow(fq, src.map(str::to_string)))
    }

    /// Parses an x SPEC.
    ///
    /// # Errors
    /// Unknown quantities.
    pub fn parse(s: &str) -> Result<XAxis> {
        Self::parse_for(s, "--x")
    }

    /// How this quantity is normalized as the y axis of a two-variable space: magnitudes
    /// (vector magnitude, vorticity) keep their zero.
    pub fn scale(&self) -> voxmix::features::pair::AxisScale {
        use voxmix::features::pair::AxisScale;
        match self {
            XAxis::Flow(FlowQuantity::Magnitude | FlowQuantity::Vorticity, _) => {
                AxisScale::Magnitude
            }
            _ => AxisScale::MinMax,
        }
    }
}

impl YAxis {
    /// Parses a y SPEC.
    ///
    /// # Errors
    /// Unknown quantities.
    pub fn parse(s: &str) -> Result<YAxis> {
        let t = s.trim();
        if t == "gradient" || t == GRADIENT_NAME {
            return Ok(YAxis::Gradient);
        }
        Ok(YAxis::Of(XAxis::parse_for(t, "--y")?))
    }
}

/// Two axes name the same quantity (a source left out matches any field name).
fn same_axis(a: &XAxis, b: &XAxis) -> bool {
    match (a, b) {
        (XAxis::Value, XAxis::Value) => true,
        (XAxis::Other(f), XAxis::Other(g)) => f == g,
        (XAxis::Flow(q, f), XAxis::Flow(r, g)) => q == r && (f.is_none() || g.is_none() || f == g),
        _ => false,
    }
}

impl AxisArgs {
    /// The x axis from the flags, else the model's (`axes[0]` of its feature space), else
    /// `value`; a flag that disagrees with the model is an error naming both.
    ///
    /// # Errors
    /// Bad specs, a flag that contradicts the model.
    pub fn resolve(&self, model_axes: Option<&[String; 2]>) -> Result<XAxis> {
        let from_model = match model_axes {
            Some(a) => Some(XAxis::parse(&a[0]).map_err(|e| {
                anyhow::anyhow!("the model's x axis `{}` is not one voxmix reads: {e}", a[0])
            })?),
            None => None,
        };
        match (self.x.as_deref().map(XAxis::parse).transpose()?, from_model) {
            (Some(x), Some(m)) if !same_axis(&x, &m) => bail!(
                "--x {} contradicts the model, which was fitted on `{}`; leave --x out to use the model's axis",
                self.x.as_deref().unwrap_or_default(),
                model_axes.map(|a| a[0].as_str()).unwrap_or_default()
            ),
            (Some(x), _) => Ok(x),
            (None, Some(m)) => Ok(m),
            (None, None) => Ok(XAxis::Value),
        }
    }

    /// The y axis from the flags, else the model's (`axes[1]`), else `gradient`; a flag that
    /// disagrees with the model is an error naming both.
    ///
    /// # Errors
    /// Bad specs, a flag that contradicts the model.
    pub fn resolve_y(&self, model_axes: Option<&[String; 2]>) -> Result<YAxis> {
        let from_model = match model_axes {
            Some(a) => Some(YAxis::parse(&a[1]).map_err(|e| {
                anyhow::anyhow!("the model's y axis `{}` is not one voxmix reads: {e}", a[1])
            })?),
            None => None,
        };
        let same = |a: &YAxis, b: &YAxis| match (a, b) {
            (YAxis::Gradient, YAxis::Gradient) => true,
            (YAxis::Of(p), YAxis::Of(q)) => same_axis(p, q),
            _ => false,
        };
        match (self.y.as_deref().map(YAxis::parse).transpose()?, from_model) {
            (Some(y), Some(m)) if !same(&y, &m) => bail!(
                "--y {} contradicts the model, which was fitted on `{}`; leave --y out to use the model's axis",
                self.y.as_deref().unwrap_or_default(),
                model_axes.map(|a| a[1].as_str()).unwrap_or_default()
            ),
            (Some(y), _) => Ok(y),
            (None, Some(m)) => Ok(m),
            (None, None) => Ok(YAxis::Gradient),
        }
    }
}

/// The inputs of a two-variable space: the x and y volumes on one grid, the y axis's
/// scale and the model file's axis names.
pub struct PairInput {
    /// The x axis's quantity.
    pub x: Volume,
    /// The y axis's quantity.
    pub y: Volume,
    /// How y is normalized.
    pub y_scale: voxmix::features::pair::AxisScale,
    /// Axis names for the model file.
    pub names: [String; 2],
}

impl PairInput {
    /// The pair features, normalized by `norm` (a model's feature space) or by the volumes.
    ///
    /// # Errors
    /// Different grids, constant axes, bad ranges.
    pub fn features(
        &self,
        norm: Option<&voxmix::features::Normalization>,
    ) -> Result<voxmix::features::Features64> {
        Ok(voxmix::features::pair::compute_pair_f64(
            &self.x,
            &self.y,
            norm.map(|n| (n.vmin, n.vmax)),
            norm.and_then(|n| n.y_range),
            self.y_scale,
        )?)
    }
}

impl VolumeArgs {
    /// The scalar volume of an axis and its model file name: the file's values, another
    /// file's or field's values, or the flow quantity of its vector field (on `ctx`'s GPU,
    /// else in f64).
    ///
    /// # Errors
    /// Reader errors; a file without the field.
    pub fn open_quantity(
        &self,
        x: &XAxis,
        ctx: Option<&voxmix::gpu::Context>,
    ) -> Result<(Volume, String)> {
        match x {
            XAxis::Value => Ok((self.open()?, "value".into())),
            XAxis::Other(src) => {
                let mut o = self.options()?;
                let path = std::path::Path::new(src);
                let header = volume::probe(&self.volume, &o);
                let steps = header.as_ref().map_or(1, |h| h.steps);
                let nrrd = volume::detect(&self.volume, &o).ok() == Some(volume::FileFormat::Nrrd);
                let vol = if path.exists() {
                    o.field = None;
                    volume::open(path, &o)?
                } else if let (Ok(i), true, true) = (src.parse::<usize>(), nrrd, header.is_err()) {
                    // A component of a multi-component NRRD (sizes C X Y Z).
                    volume::open_component(&self.volume, &o, i)?
                } else if let (Ok(i), true) = (src.parse::<usize>(), steps > 1) {
                    // An index into the 4th dimension of a 4D input (NIfTI, NRRD, MetaImage).
                    if i >= steps {
                        bail!(
                            "value:{i}: {} has {steps} volumes along its 4th dimension (0..{})",
                            self.volume.display(),
                            steps - 1
                        );
                    }
                    volume::open_4d(&self.volume, &o)?.swap_remove(i)
                } else {
                    if !volume::probe(&self.volume, &self.options()?)
                        .map(|h| h.field.is_some())
                        .unwrap_or(false)
                    {
                        bail!(
                            "value:{src}: no such file, and {} has no named fields or 4th dimension to read `{src}` from; give the path of a volume on the same grid",
                            self.volume.display()
                        );
                    }
                    o.field = Some(src.clone());
                    volume::open(&self.volume, &o)?
                };
                Ok((vol, format!("value:{src}")))
            }
            XAxis::Flow(q, field) => {
                let mut o = self.options()?;
                if field.is_some() {
                    o.field.clone_from(field);
                }
                let d = volume::open_vectors(&self.volume, &o)?;
                let name = d.field.clone();
                let field = VectorField::from_data(d)?;
                // On the GPU: `glsl/features/flow.comp`, streamed in z-slabs (f32); else the
                // f64 twin.
                let gpu = match ctx {
                    Some(c) => match flow_quantity_gpu(c, &field, *q, None) {
                        Ok((v, _)) => Some(v),
                        // A layer beyond one storage binding: the f64 twin instead.
                        Err(voxmix::features::FeatureError::TooLarge(_)) => None,
                        Err(e) => return Err(e.into()),
                    },
                    None => None,
                };
                let mut vol = match gpu {
                    Some(v) => Volume {
                        dims: field.dims,
                        spacing: field.spacing,
                        data: voxmix::volume::VoxelData::F32(v),
                        source: format!("{} of {}", q.name(), field.source),
                    },
                    None => field.quantity_volume(*q),
                };
                if let Some(m) = &o.mask {
                    volume::apply_mask(&mut vol, &volume::open_mask(m, &o)?)?;
                }
                Ok((vol, format!("{}:{name}", q.name())))
            }
        }
    }

    /// The scalar volume of the x axis of a value × gradient space and the model file's
    /// axis names.
    ///
    /// # Errors
    /// Reader errors; a file without the vector field.
    pub fn open_axis(
        &self,
        x: &XAxis,
        ctx: Option<&voxmix::gpu::Context>,
    ) -> Result<(Volume, [String; 2])> {
        let (vol, name) = self.open_quantity(x, ctx)?;
        Ok((vol, [name, GRADIENT_NAME.into()]))
    }

    /// The two volumes of a two-variable space.
    ///
    /// # Errors
    /// Reader errors; volumes on different grids (naming both files).
    pub fn open_pair(
        &self,
        x: &XAxis,
        y: &XAxis,
        ctx: Option<&voxmix::gpu::Context>,
    ) -> Result<PairInput> {
        if same_axis(x, y) {
            bail!(
                "--x and --y name the same quantity ({x:?}); a two-variable space needs two different quantities (or --y gradient)"
            );
        }
        let (xv, xn) = self.open_quantity(x, ctx)?;
        let (yv, yn) = self.open_quantity(y, ctx)?;
        voxmix::features::pair::check_same_grid(&xv, &yv)?;
        Ok(PairInput {
            x: xv,
            y: yv,
            y_scale: y.scale(),
            names: [xn, yn],
        })
    }
}
