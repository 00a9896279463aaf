//! Flags shared by several commands, declared once and flattened into each: how to read a
//! volume ([`VolumeArgs`], [`RawArgs`]), EM settings ([`EmArgs`]), histogram bins.

use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};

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
