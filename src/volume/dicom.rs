//! DICOM reader: a folder of single-frame slices (one series), or one multi-frame
//! (e.g. Enhanced MR/CT) object. Parsing and pixel decoding are the dicom-rs crates'
//! (`dicom-object`, `dicom-pixeldata`); this module turns objects into a regular grid.
//!
//! # A folder of slices
//! - Every regular file in the folder (not its subfolders) that carries the DICOM preamble
//!   (`DICM` at byte 128) is read up to its pixel data; other files are ignored.
//! - One series: the files are grouped by SeriesInstanceUID. With several series,
//!   [`OpenOptions::series_uid`] picks one (`--series-uid`); without it the error lists them.
//! - Order: slices are sorted by the projection of ImagePositionPatient on the slice normal
//!   (row direction × column direction of ImageOrientationPatient), not by file name or
//!   InstanceNumber.
//! - Geometry: x runs along the rows (spacing PixelSpacing[1]), y down the columns
//!   (PixelSpacing[0]), z along the normal (the mean distance between neighbouring slices).
//!   Refused with a one-line error: mixed orientations, rows/columns or pixel spacing that
//!   differ between slices, two slices at one position, gaps (a distance that is a multiple
//!   of the others) and otherwise unequal spacing (more than 1 % from the mean).
//!
//! # One multi-frame object
//! Frames are ordered by the per-frame PlanePositionSequence when every frame has one
//! (with the same checks as slices), else kept in file order. Spacing comes from the
//! PixelMeasuresSequence of the shared (else first per-frame) functional groups, else
//! PixelSpacing and SpacingBetweenSlices / SliceThickness at the top level; 1 where none
//! is given. A single-frame object alone is a volume one voxel thick.
//!
//! # Time series (4D)
//! A folder whose slices repeat positions is a time series when the slices tell their time
//! steps apart; each step is then one volume, ordered by position as above, and
//! [`VolumeHeader::steps`] counts the steps. What tells the steps apart, first found on every
//! slice: TemporalPositionIdentifier (0020,0100) or TriggerTime (0018,1060), whose equal
//! values make one step; else AcquisitionTime (0008,0032) or ContentTime (0008,0033), which
//! differ between the slices of one step too, so the k-th earliest slice at each position
//! belongs to step k. Steps are ordered by identifier or time. Every step needs exactly one
//! slice at each position; a step that lacks one or holds two, and NumberOfTemporalPositions
//! (0020,0105) other than the number of steps, are refused with a one-line error naming the
//! step and the position. A folder whose positions do not repeat is one volume as before,
//! whatever its time fields say.
//!
//! A multi-frame object is a time series the same way when its per-frame positions
//! (PlanePositionSequence) repeat, or, without per-frame positions, when its per-frame
//! FrameContentSequence > TemporalPositionIndex (0020,9128) takes several values. Equal
//! TemporalPositionIndex values (else equal NominalCardiacTriggerDelayTime) make one step;
//! without either, the k-th frame at each position (by FrameAcquisitionDateTime, else file
//! order) belongs to step k. Without per-frame positions the frames of one step stay in file
//! order.
//!
//! The time between steps ([`VolumeHeader::time_spacing`], seconds) is the mean difference
//! of the step times, each the earliest trigger time, else acquisition time, else content
//! time of its slices or frames; it is left out where the times do not rise.
//!
//! # Values
//! RescaleSlope / RescaleIntercept (top level or per frame) are applied. Without rescaling
//! the stored type is kept (8/16/32-bit, signed per PixelRepresentation); with it the
//! volume is F32 for up to 16-bit data and F64 for 32-bit data, as for NIfTI scaling.
//! Only one sample per pixel (MONOCHROME) is read.
//!
//! # Transfer syntaxes
//! Those the registry decodes with the features built in: the uncompressed ones, deflate,
//! RLE lossless and JPEG (baseline, extended, lossless). Others are refused up front with
//! their name and UID.
//!
//! # Untrusted lengths
//! Before the parser sees a file, [`check_lengths`] walks its element headers and refuses
//! any element or item whose declared length runs past the end of the file, so a damaged
//! header cannot make the parser allocate more than the file holds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dicom_core::dictionary::{DataDictionary, DataDictionaryEntry, VirtualVr};
use dicom_core::VR;
use dicom_dictionary_std::{tags, StandardDataDictionary};
use dicom_object::{InMemDicomObject, OpenFileOptions, Tag};
use dicom_pixeldata::PixelDecoder;
use dicom_transfer_syntax_registry::{TransferSyntaxIndex, TransferSyntaxRegistry};

use super::header::{
    check_spacing, checked_bytes, DataSource, Encoding, Endian, FileFormat, OpenOptions,
    TimeSpacing, VolumeHeader,
};
use super::{Result, VolumeError, VoxelData, VoxelType};

/// Relative tolerance on slice distances and pixel spacing.
const SPACING_TOL: f64 = 0.01;
/// Tolerance on direction cosines.
const ORIENT_TOL: f64 = 1e-4;

/// True when `head` (the first bytes of a file) carries the DICOM preamble.
pub(crate) fn has_preamble(head: &[u8]) -> bool {
    head.len() >= 132 && &head[128..132] == b"DICM"
}

/// True when `path` is a folder holding at least one DICOM file (checked by preamble).
pub(crate) fn folder_has_dicom(path: &Path) -> bool {
    dicom_files(path).is_ok_and(|f| !f.is_empty())
}

/// The DICOM files (by preamble) directly inside `dir`, sorted by name.
fn dicom_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    use std::io::Read;
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if !p.is_file() {
            continue;
        }
        let mut head = Vec::with_capacity(132);
        if std::fs::File::open(&p)
            .and_then(|f| f.take(132).read_to_end(&mut head))
            .is_ok()
            && has_preamble(&head)
        {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

fn fmt_err(path: &Path, what: impl Into<String>) -> VolumeError {
    VolumeError::format(path.display().to_string(), what)
}

/// Walks the element headers of a DICOM file (`bytes` from the preamble on) and refuses
/// declared lengths that run past the end. Stops quietly where it cannot follow the
/// encoding (big-endian or deflated data sets, undefined-length UN): there the parser's own
/// checks apply.
pub(crate) fn check_lengths(bytes: &[u8]) -> std::result::Result<(), String> {
    if !has_preamble(bytes) {
        return Err("no DICOM preamble (`DICM` at byte 128); this is not a DICOM file".into());
    }
    let n = bytes.len();
    let u16_at = |p: usize| u16::from_le_bytes([bytes[p], bytes[p + 1]]);
    let u32_at =
        |p: usize| u32::from_le_bytes([bytes[p], bytes[p + 1], bytes[p + 2], bytes[p + 3]]);
    let mut pos = 132usize;
    let mut ts = String::new();
    let mut implicit = false;
    let mut in_meta = true;
    let mut fragments = false;
    while pos + 8 <= n {
        let group = u16_at(pos);
        let elem = u16_at(pos + 2);
        if in_meta && group != 0x0002 {
            in_meta = false;
            let ts = ts.trim_end_matches(['\0', ' ']);
            match ts {
                "1.2.840.10008.1.2" => implicit = true,
                // Big-endian or deflated data sets: leave them to the parser.
                "1.2.840.10008.1.2.2" | "1.2.840.10008.1.2.1.99" => return Ok(()),
                _ => {}
            }
        }
        let tag = format!("({group:04X},{elem:04X})");
        let long = |pos: usize, len: u64| -> std::result::Result<(), String> {
            if len != 0xFFFF_FFFF && pos as u64 + len > n as u64 {
                Err(format!(
                    "element {tag} declares {len} bytes but only {} remain; the file is truncated or damaged",
                    n - pos
                ))
            } else {
                Ok(())
            }
        };
        if group == 0xFFFE {
            // Items and delimiters: tag + 32-bit length, no VR.
            let len = u32_at(pos + 4) as u64;
            pos += 8;
            long(pos, len)?;
            match elem {
                0xE000 if fragments && len != 0xFFFF_FFFF => pos += len as usize,
                0xE0DD => fragments = false,
                _ => {}
            }
            continue;
        }
        let (vr, len, header): (Option<[u8; 2]>, u64, usize) = if implicit && !in_meta {
            (None, u32_at(pos + 4) as u64, 8)
        } else {
            let vr = [bytes[pos + 4], bytes[pos + 5]];
            if matches!(
                &vr,
                b"OB"
                    | b"OD"
                    | b"OF"
                    | b"OL"
                    | b"OV"
                    | b"OW"
                    | b"SQ"
                    | b"UC"
                    | b"UR"
                    | b"UT"
                    | b"UN"
                    | b"SV"
                    | b"UV"
            ) {
                if pos + 12 > n {
                    break;
                }
                (Some(vr), u32_at(pos + 8) as u64, 12)
            } else {
                (Some(vr), u16_at(pos + 6) as u64, 8)
            }
        };
        pos += header;
        long(pos, len)?;
        let is_sq = match vr {
            Some(v) => &v == b"SQ",
            None => StandardDataDictionary
                .by_tag(Tag(group, elem))
                .is_some_and(|e| matches!(e.vr(), VirtualVr::Exact(VR::SQ))),
        };
        if len == 0xFFFF_FFFF {
            if group == 0x7FE0 && elem == 0x0010 {
                fragments = true;
            } else if !is_sq && vr.is_some_and(|v| &v == b"UN") {
                return Ok(());
            }
            // Sequences (and implicit undefined lengths, which are sequences): descend.
            continue;
        }
        if is_sq {
            continue;
        }
        if in_meta && group == 0x0002 && elem == 0x0010 {
            ts = String::from_utf8_lossy(&bytes[pos..pos + len as usize]).into_owned();
        }
        pos += len as usize;
    }
    Ok(())
}

/// The header of one object (file), read up to its pixel data.
struct Slice {
    path: PathBuf,
    series: String,
    rows: usize,
    cols: usize,
    frames: usize,
    bits: u16,
    signed: bool,
    samples: u16,
    orientation: Option<[f64; 6]>,
    position: Option<[f64; 3]>,
    pixel_spacing: Option<[f64; 2]>,
    slice_gap: Option<f64>,
    rescaled: bool,
    transfer_syntax: String,
    modality: String,
    /// What the slice tells about its time step.
    time: TimeTags,
    /// NumberOfTemporalPositions (0020,0105), when present and positive.
    temporal_positions: Option<u32>,
}

/// What one slice or frame tells about its time step (module docs, "Time series").
#[derive(Clone, Copy, Debug, Default)]
struct TimeTags {
    /// Index of the step: TemporalPositionIdentifier of a slice, TemporalPositionIndex of a
    /// frame.
    index: Option<i64>,
    /// Trigger delay, seconds: TriggerTime of a slice, NominalCardiacTriggerDelayTime of a
    /// frame.
    trigger: Option<f64>,
    /// Acquisition clock time, seconds: AcquisitionTime of a slice (since midnight),
    /// FrameAcquisitionDateTime of a frame.
    acquired: Option<f64>,
    /// ContentTime of a slice, seconds since midnight.
    content: Option<f64>,
}

/// Names of the [`TimeTags`] fields of slices, in field order.
const SLICE_TIME_FIELDS: [&str; 4] = [
    "TemporalPositionIdentifier (0020,0100)",
    "TriggerTime (0018,1060)",
    "AcquisitionTime (0008,0032)",
    "ContentTime (0008,0033)",
];

/// Names of the [`TimeTags`] fields of frames, in field order.
const FRAME_TIME_FIELDS: [&str; 4] = [
    "TemporalPositionIndex (0020,9128)",
    "NominalCardiacTriggerDelayTime (0020,9153)",
    "FrameAcquisitionDateTime (0018,9074)",
    "ContentTime (0008,0033)",
];

/// Reads the file into memory (bounded by `max_bytes`), checks its lengths, parses it.
fn read_object(
    path: &Path,
    opts: &OpenOptions,
    header_only: bool,
) -> Result<dicom_object::DefaultDicomObject> {
    let name = path.display().to_string();
    let len = std::fs::metadata(path)
        .map_err(|e| VolumeError::io(name.clone(), e))?
        .len();
    if len > opts.max_bytes {
        return Err(VolumeError::TooLarge {
            path: name,
            needed: len,
            limit: opts.max_bytes,
        });
    }
    let bytes = std::fs::read(path).map_err(|e| VolumeError::io(name.clone(), e))?;
    check_lengths(&bytes).map_err(|m| fmt_err(path, m))?;
    let mut o = OpenFileOptions::new();
    if header_only {
        o = o.read_until(tags::PIXEL_DATA);
    }
    o.open_file(path).map_err(|e| {
        fmt_err(
            path,
            format!(
                "cannot parse the DICOM object ({}); the file is damaged or uses an unknown transfer syntax",
                one_line(&e.to_string())
            ),
        )
    })
}

fn one_line(s: &str) -> String {
    s.lines().next().unwrap_or("").chars().take(200).collect()
}

/// First item of sequence `seq` in `obj`, if any.
fn first_item(obj: &InMemDicomObject, seq: Tag) -> Option<&InMemDicomObject> {
    obj.get(seq)?.items()?.first()
}

fn floats(obj: &InMemDicomObject, tag: Tag) -> Option<Vec<f64>> {
    obj.get(tag)?.to_multi_float64().ok()
}

/// The first value of `tag`, when it is a finite number.
fn float(obj: &InMemDicomObject, tag: Tag) -> Option<f64> {
    floats(obj, tag)?.first().copied().filter(|v| v.is_finite())
}

/// The text of `tag` without padding, when present and not empty.
fn text(obj: &InMemDicomObject, tag: Tag) -> Option<String> {
    let s = obj.get(tag)?.to_str().ok()?;
    let s = s.trim_matches(['\0', ' ']);
    (!s.is_empty()).then(|| s.to_string())
}

/// Seconds since midnight of a DICOM TM value (`HHMMSS.FFFFFF`, minutes and seconds
/// optional; the old `HH:MM:SS` form too).
fn parse_tm(s: &str) -> Option<f64> {
    let s: String = s.trim().chars().filter(|&c| c != ':').collect();
    let (whole, frac) = s.split_once('.').unwrap_or((s.as_str(), ""));
    if !(2..=6).contains(&whole.len())
        || whole.len() % 2 != 0
        || !whole.bytes().all(|b| b.is_ascii_digit())
        || !frac.bytes().all(|b| b.is_ascii_digit())
    {
        return None;
    }
    let part = |k: usize| -> f64 {
        whole
            .get(2 * k..2 * k + 2)
            .and_then(|p| p.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    let (h, m, sec) = (part(0), part(1), part(2));
    if h >= 24.0 || m >= 60.0 || sec >= 61.0 {
        return None;
    }
    let frac = if frac.is_empty() {
        0.0
    } else {
        format!("0.{frac}").parse::<f64>().ok()?
    };
    Some(h * 3600.0 + m * 60.0 + sec + frac)
}

/// Seconds since 1970-01-01 of a DICOM DT value (`YYYYMMDDHHMMSS.FFFFFF&ZZXX`; the time and
/// the UTC offset are optional, the offset is ignored).
fn parse_dt(s: &str) -> Option<f64> {
    let s = s.trim();
    let s = s.split(['+', '-']).next().unwrap_or("");
    let (date, time) = (s.get(..8)?, s.get(8..).unwrap_or(""));
    if !date.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let num = |r: std::ops::Range<usize>| date.get(r).and_then(|p| p.parse::<i64>().ok());
    let (y, m, d) = (num(0..4)?, num(4..6)?, num(6..8)?);
    if !(1..=12).contains(&m) || !(1..=31).contains(&d) {
        return None;
    }
    let t = if time.is_empty() {
        0.0
    } else {
        parse_tm(time)?
    };
    Some(days_from_civil(y, m, d) as f64 * 86400.0 + t)
}

/// Days from 1970-01-01 to a date of the proleptic Gregorian calendar.
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// What the per-frame functional groups item of one frame tells about its time step.
fn frame_time(item: &InMemDicomObject) -> TimeTags {
    let content = first_item(item, tags::FRAME_CONTENT_SEQUENCE);
    TimeTags {
        index: content
            .and_then(|c| c.get(tags::TEMPORAL_POSITION_INDEX))
            .and_then(|e| e.to_int::<i64>().ok()),
        trigger: first_item(item, tags::CARDIAC_SYNCHRONIZATION_SEQUENCE)
            .and_then(|c| float(c, tags::NOMINAL_CARDIAC_TRIGGER_DELAY_TIME))
            .map(|ms| ms / 1000.0),
        acquired: content
            .and_then(|c| text(c, tags::FRAME_ACQUISITION_DATE_TIME))
            .and_then(|s| parse_dt(&s)),
        content: None,
    }
}

/// `tag` from the top level, else from `seq` in the shared, else the first per-frame,
/// functional groups.
fn floats_grouped(obj: &InMemDicomObject, seq: Tag, tag: Tag) -> Option<Vec<f64>> {
    floats(obj, tag).or_else(|| {
        [
            tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE,
            tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
        ]
        .iter()
        .find_map(|&g| floats(first_item(first_item(obj, g)?, seq)?, tag))
    })
}

/// (RescaleSlope, RescaleIntercept) pairs: the top-level ones, else one per frame from the
/// per-frame PixelValueTransformationSequence, else the shared one; empty when none.
fn rescales(obj: &InMemDicomObject) -> Vec<(f64, f64)> {
    let one = |o: &InMemDicomObject| -> Option<(f64, f64)> {
        let s = floats(o, tags::RESCALE_SLOPE).and_then(|v| v.first().copied());
        let i = floats(o, tags::RESCALE_INTERCEPT).and_then(|v| v.first().copied());
        (s.is_some() || i.is_some()).then(|| (s.unwrap_or(1.0), i.unwrap_or(0.0)))
    };
    if let Some(p) = one(obj) {
        return vec![p];
    }
    let grouped = |g: Tag| -> Vec<(f64, f64)> {
        obj.get(g)
            .and_then(|e| e.items())
            .map(|items| {
                items
                    .iter()
                    .filter_map(|it| {
                        one(first_item(it, tags::PIXEL_VALUE_TRANSFORMATION_SEQUENCE)?)
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    let per = grouped(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE);
    if per.is_empty() {
        grouped(tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE)
    } else {
        per
    }
}

fn slice_of(path: &Path, opts: &OpenOptions) -> Result<Slice> {
    let obj = read_object(path, opts, true)?;
    let ts_uid = obj
        .meta()
        .transfer_syntax()
        .trim_end_matches(['\0', ' '])
        .to_string();
    let int = |tag: Tag, field: &str| -> Result<u32> {
        obj.get(tag)
            .and_then(|e| e.to_int::<u32>().ok())
            .ok_or_else(|| {
                fmt_err(
                    path,
                    format!("field `{field}` is missing or not a number; not an image"),
                )
            })
    };
    let rows = int(tags::ROWS, "Rows")? as usize;
    let cols = int(tags::COLUMNS, "Columns")? as usize;
    let frames = obj
        .get(tags::NUMBER_OF_FRAMES)
        .and_then(|e| e.to_int::<u32>().ok())
        .unwrap_or(1)
        .max(1) as usize;
    let bits = int(tags::BITS_ALLOCATED, "BitsAllocated")? as u16;
    let signed = obj
        .get(tags::PIXEL_REPRESENTATION)
        .and_then(|e| e.to_int::<u16>().ok())
        .unwrap_or(0)
        == 1;
    let samples = obj
        .get(tags::SAMPLES_PER_PIXEL)
        .and_then(|e| e.to_int::<u16>().ok())
        .unwrap_or(1);
    let orientation = floats_grouped(
        &obj,
        tags::PLANE_ORIENTATION_SEQUENCE,
        tags::IMAGE_ORIENTATION_PATIENT,
    )
    .filter(|v| v.len() == 6 && v.iter().all(|x| x.is_finite()))
    .map(|v| [v[0], v[1], v[2], v[3], v[4], v[5]]);
    let position = floats(&obj, tags::IMAGE_POSITION_PATIENT)
        .filter(|v| v.len() == 3 && v.iter().all(|x| x.is_finite()))
        .map(|v| [v[0], v[1], v[2]]);
    let pixel_spacing = floats_grouped(&obj, tags::PIXEL_MEASURES_SEQUENCE, tags::PIXEL_SPACING)
        .filter(|v| v.len() == 2)
        .map(|v| [v[0], v[1]]);
    let slice_gap = floats_grouped(
        &obj,
        tags::PIXEL_MEASURES_SEQUENCE,
        tags::SPACING_BETWEEN_SLICES,
    )
    .or_else(|| floats_grouped(&obj, tags::PIXEL_MEASURES_SEQUENCE, tags::SLICE_THICKNESS))
    .and_then(|v| v.first().copied());
    let rescaled = rescales(&obj).iter().any(|&(s, i)| s != 1.0 || i != 0.0);
    Ok(Slice {
        path: path.to_path_buf(),
        series: obj
            .get(tags::SERIES_INSTANCE_UID)
            .and_then(|e| e.to_str().ok())
            .map(|s| s.trim_end_matches(['\0', ' ']).to_string())
            .unwrap_or_default(),
        rows,
        cols,
        frames,
        bits,
        signed,
        samples,
        orientation,
        position,
        pixel_spacing,
        slice_gap,
        rescaled,
        transfer_syntax: ts_uid,
        modality: obj
            .get(tags::MODALITY)
            .and_then(|e| e.to_str().ok())
            .map(|s| s.trim().to_string())
            .unwrap_or_default(),
        time: TimeTags {
            index: obj
                .get(tags::TEMPORAL_POSITION_IDENTIFIER)
                .and_then(|e| e.to_int::<i64>().ok()),
            trigger: float(&obj, tags::TRIGGER_TIME).map(|ms| ms / 1000.0),
            acquired: text(&obj, tags::ACQUISITION_TIME).and_then(|s| parse_tm(&s)),
            content: text(&obj, tags::CONTENT_TIME).and_then(|s| parse_tm(&s)),
        },
        temporal_positions: obj
            .get(tags::NUMBER_OF_TEMPORAL_POSITIONS)
            .and_then(|e| e.to_int::<u32>().ok())
            .filter(|&n| n > 0),
    })
}

/// Name of a transfer syntax, and whether its pixel data can be decoded here.
fn transfer_syntax(uid: &str) -> (String, bool) {
    match TransferSyntaxRegistry.get(uid) {
        Some(ts) => (ts.name().to_string(), ts.can_decode_all()),
        None => ("an unknown transfer syntax".to_string(), false),
    }
}

fn check_decodable(s: &Slice) -> Result<()> {
    let (name, ok) = transfer_syntax(&s.transfer_syntax);
    if ok {
        return Ok(());
    }
    Err(fmt_err(
        &s.path,
        format!(
            "transfer syntax {name} ({}) is not one voxmix decodes (uncompressed, deflate, RLE, JPEG); \
             convert the files to uncompressed DICOM (e.g. `gdcmconv --raw` or `dcmdjpeg`)",
            s.transfer_syntax
        ),
    ))
}

fn voxel_types(s: &Slice) -> Result<(VoxelType, VoxelType)> {
    if s.samples != 1 {
        return Err(fmt_err(
            &s.path,
            format!(
                "field `SamplesPerPixel`: {} samples (colour); voxmix reads scalar (MONOCHROME) images",
                s.samples
            ),
        ));
    }
    let stored = match (s.bits, s.signed) {
        (8, false) => VoxelType::U8,
        (8, true) => VoxelType::I8,
        (16, false) => VoxelType::U16,
        (16, true) => VoxelType::I16,
        (32, false) => VoxelType::U32,
        (32, true) => VoxelType::I32,
        (b, _) => {
            return Err(fmt_err(
                &s.path,
                format!("field `BitsAllocated`: {b}; voxmix reads 8, 16 and 32-bit pixels"),
            ))
        }
    };
    let mem = match (s.rescaled, s.bits) {
        (false, _) => stored,
        (true, 32) => VoxelType::F64,
        (true, _) => VoxelType::F32,
    };
    Ok((stored, mem))
}

/// Sorts positions along `normal` and checks they form a regular grid. Returns the order
/// (indices into `pos`) and the mean distance.
fn order_positions(
    pos: &[[f64; 3]],
    normal: [f64; 3],
    names: &dyn Fn(usize) -> String,
    path: &Path,
) -> Result<(Vec<usize>, f64)> {
    let d: Vec<f64> = pos
        .iter()
        .map(|p| p[0] * normal[0] + p[1] * normal[1] + p[2] * normal[2])
        .collect();
    let mut order: Vec<usize> = (0..pos.len()).collect();
    order.sort_by(|&a, &b| d[a].total_cmp(&d[b]));
    if pos.len() < 2 {
        return Ok((order, f64::NAN));
    }
    let steps: Vec<f64> = order.windows(2).map(|w| d[w[1]] - d[w[0]]).collect();
    let mean = (d[order[order.len() - 1]] - d[order[0]]) / steps.len() as f64;
    let mut sorted = steps.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    for (i, &s) in steps.iter().enumerate() {
        let (a, b) = (names(order[i]), names(order[i + 1]));
        if s <= median.abs() * 1e-3 || s <= 1e-6 {
            return Err(fmt_err(
                path,
                format!(
                    "two slices at the same position ({a} and {b}, {:.4} along the normal); \
                     the series holds duplicates or several volumes: keep one volume per folder",
                    d[order[i]]
                ),
            ));
        }
        if (s - median).abs() > SPACING_TOL * median {
            let k = s / median;
            let what = if k > 1.5 && (k - k.round()).abs() < 0.1 {
                format!(
                    "a gap: {a} and {b} are {s:.4} apart, {:.0} times the spacing {median:.4} of the others \
                     ({:.0} slice(s) missing)",
                    k.round(),
                    k.round() - 1.0
                )
            } else {
                format!(
                    "unequal slice spacing: {a} and {b} are {s:.4} apart, the others {median:.4}"
                )
            };
            return Err(fmt_err(
                path,
                format!("{what}; voxmix needs equally spaced slices: add the missing slices or resample the series"),
            ));
        }
    }
    Ok((order, mean))
}

fn normal_of(o: [f64; 6]) -> [f64; 3] {
    let (r, c) = ([o[0], o[1], o[2]], [o[3], o[4], o[5]]);
    let n = [
        r[1] * c[2] - r[2] * c[1],
        r[2] * c[0] - r[0] * c[2],
        r[0] * c[1] - r[1] * c[0],
    ];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if len > 0.0 {
        [n[0] / len, n[1] / len, n[2] / len]
    } else {
        [0.0, 0.0, 1.0]
    }
}

fn dot(p: [f64; 3], n: [f64; 3]) -> f64 {
    p[0] * n[0] + p[1] * n[1] + p[2] * n[2]
}

/// One time field of [`TimeTags`], seconds.
type TimeOf = fn(&TimeTags) -> Option<f64>;

/// The slices or frames of a series, for [`time_steps`].
struct StepInput<'a> {
    tags: &'a [TimeTags],
    /// Projection of each item's position on the slice normal, when every item has one.
    along: Option<&'a [f64]>,
    /// Names of the [`TimeTags`] fields for messages.
    fields: [&'static str; 4],
    /// `slice` or `frame`.
    unit: &'static str,
    /// True when file order is meaningful (the frames of one object): it then orders the
    /// items at one position where no time field does.
    file_order: bool,
    names: &'a dyn Fn(usize) -> String,
    path: &'a Path,
}

/// The time steps of a 4D series.
struct Steps {
    /// Items of each step, in step order, not yet ordered by position.
    members: Vec<Vec<usize>>,
    /// The field that tells the steps apart.
    key: &'static str,
    /// Seconds between steps, where the items carry times that rise step by step.
    spacing: Option<f64>,
}

/// Groups projections on the slice normal into positions: the position of each item
/// (0 = lowest) and the projection of each position.
fn positions_of(along: &[f64]) -> (Vec<usize>, Vec<f64>) {
    let mut order: Vec<usize> = (0..along.len()).collect();
    order.sort_by(|&a, &b| along[a].total_cmp(&along[b]));
    let max_gap = order
        .windows(2)
        .map(|w| along[w[1]] - along[w[0]])
        .fold(0.0, f64::max);
    // Slices of one position in different steps carry the same written position; the
    // tolerance only absorbs rounding of the decimal strings.
    let eps = (max_gap * 1e-3).max(1e-4);
    let mut id = vec![0; along.len()];
    let mut centres: Vec<f64> = Vec::new();
    let mut last = f64::NEG_INFINITY;
    for &i in &order {
        if centres.is_empty() || along[i] - last > eps {
            centres.push(along[i]);
        }
        last = along[i];
        id[i] = centres.len() - 1;
    }
    (id, centres)
}

/// The most common of `sizes` (the larger on a tie); 0 for none.
fn mode(sizes: &[usize]) -> usize {
    let mut count: BTreeMap<usize, usize> = BTreeMap::new();
    for &n in sizes {
        *count.entry(n).or_default() += 1;
    }
    count
        .iter()
        .max_by_key(|&(n, c)| (*c, *n))
        .map_or(0, |(n, _)| *n)
}

/// Splits a series into time steps (module docs, "Time series"); `None` for one volume:
/// positions that do not repeat, or (without positions) fewer than two step indices.
fn time_steps(inp: &StepInput) -> Result<Option<Steps>> {
    let n = inp.tags.len();
    let tags = inp.tags;
    let pos = inp.along.map(positions_of);
    let by_index = tags.iter().all(|t| t.index.is_some());
    match &pos {
        Some((_, centres)) if centres.len() == n => return Ok(None),
        Some(_) => {}
        None => {
            let distinct: std::collections::BTreeSet<i64> =
                tags.iter().filter_map(|t| t.index).collect();
            if !by_index || distinct.len() < 2 {
                return Ok(None);
            }
        }
    }
    let unit = inp.unit;
    let (members, key, labels): (Vec<Vec<usize>>, &'static str, Vec<String>) = if by_index {
        let mut m: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
        for (i, t) in tags.iter().enumerate() {
            m.entry(t.index.unwrap_or_default()).or_default().push(i);
        }
        let key = inp.fields[0];
        let short = key.split(' ').next().unwrap_or(key);
        let labels = m.keys().map(|v| format!("{short} {v}")).collect();
        (m.into_values().collect(), key, labels)
    } else if tags.iter().all(|t| t.trigger.is_some()) {
        let trig = |i: usize| tags[i].trigger.unwrap_or_default();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| trig(a).total_cmp(&trig(b)).then(a.cmp(&b)));
        let mut members: Vec<Vec<usize>> = Vec::new();
        let mut labels = Vec::new();
        let key = inp.fields[1];
        let short = key.split(' ').next().unwrap_or(key);
        for &i in &order {
            match members.last_mut() {
                Some(g) if (trig(i) - trig(g[0])).abs() <= 1e-6 => g.push(i),
                _ => {
                    members.push(vec![i]);
                    labels.push(format!("{short} {} ms", (trig(i) * 1e6).round() / 1e3));
                }
            }
        }
        (members, key, labels)
    } else if let Some((id, centres)) = &pos {
        // Times that differ within a step too: the k-th item at each position is step k.
        let clock: Option<(TimeOf, &'static str)> = if tags.iter().all(|t| t.acquired.is_some()) {
            Some((|t| t.acquired, inp.fields[2]))
        } else if tags.iter().all(|t| t.content.is_some()) {
            Some((|t| t.content, inp.fields[3]))
        } else if inp.file_order {
            Some((|_| None, "file order"))
        } else {
            None
        };
        let Some((clock, key)) = clock else {
            let mut seen: Vec<Option<usize>> = vec![None; centres.len()];
            let (a, b) = (0..n)
                .find_map(|i| seen[id[i]].replace(i).map(|a| (a, i)))
                .unwrap_or((0, 0));
            return Err(fmt_err(
                inp.path,
                format!(
                    "{} and {} are at the same position ({:.4} along the slice normal) and no field \
                        tells time steps apart ({}, {}, {} or {} on every {unit}); the folder holds \
                        duplicates or several volumes: keep one volume per folder",
                    (inp.names)(a),
                    (inp.names)(b),
                    centres[id[a]],
                    inp.fields[0],
                    inp.fields[1],
                    inp.fields[2],
                    inp.fields[3],
                ),
            ));
        };
        let mut at: Vec<Vec<usize>> = vec![Vec::new(); centres.len()];
        for i in 0..n {
            at[id[i]].push(i);
        }
        for v in &mut at {
            v.sort_by(|&a, &b| {
                let (x, y) = (clock(&tags[a]), clock(&tags[b]));
                x.unwrap_or_default()
                    .total_cmp(&y.unwrap_or_default())
                    .then(a.cmp(&b))
            });
        }
        // Equal clock times at one position are one slice twice, not two steps.
        let twice = at.iter().find_map(|v| {
            v.windows(2).find_map(|w| {
                let (x, y) = (clock(&tags[w[0]])?, clock(&tags[w[1]])?);
                ((y - x).abs() <= 1e-6).then_some((w[0], w[1]))
            })
        });
        if let Some((a, b)) = twice {
            return Err(fmt_err(
                inp.path,
                format!(
                    "{} and {} are at the same position ({:.4} along the slice normal) with the same \
                     {key}; the folder holds duplicates: remove one of them",
                    (inp.names)(a),
                    (inp.names)(b),
                    centres[id[a]],
                ),
            ));
        }
        let sizes: Vec<usize> = at.iter().map(Vec::len).collect();
        let m = mode(&sizes);
        if let Some(c) = (0..at.len()).find(|&c| sizes[c] != m) {
            let names: Vec<String> = at[c].iter().map(|&i| (inp.names)(i)).collect();
            return Err(fmt_err(
                inp.path,
                format!(
                    "the position {:.4} along the slice normal has {} {unit}s ({}), the others {m}; \
                        with only {key} to tell the time steps apart every position needs one {unit} per \
                        step: add the missing {unit}s or remove the extra ones",
                    centres[c],
                    sizes[c],
                    names.join(", ")
                ),
            ));
        }
        let members = (0..m).map(|t| at.iter().map(|v| v[t]).collect()).collect();
        let short = key.split(' ').next().unwrap_or(key);
        let labels = (0..m)
            .map(|t| format!("number {} by {short}", t + 1))
            .collect();
        (members, key, labels)
    } else {
        return Ok(None);
    };
    // Every step: one item at each position (with positions), else as many items.
    let sizes: Vec<usize> = members.iter().map(Vec::len).collect();
    let m = mode(&sizes);
    let mut bad: Option<(usize, String)> = None;
    for (t, g) in members.iter().enumerate() {
        let what = match &pos {
            Some((id, centres)) => {
                let mut count = vec![0usize; centres.len()];
                for &i in g {
                    count[id[i]] += 1;
                }
                let mut what = Vec::new();
                let missing: Vec<usize> = (0..centres.len()).filter(|&c| count[c] == 0).collect();
                if let Some(&c) = missing.first() {
                    let there = members
                        .iter()
                        .enumerate()
                        .find_map(|(u, h)| Some((u, *h.iter().find(|&&i| id[i] == c)?)))
                        .map(|(u, i)| format!(" (step {u} has {} there)", (inp.names)(i)))
                        .unwrap_or_default();
                    what.push(format!(
                        "none at {:.4} along the slice normal{there}{}",
                        centres[c],
                        if missing.len() > 1 {
                            format!(" (and {} more positions)", missing.len() - 1)
                        } else {
                            String::new()
                        }
                    ));
                }
                if let Some(c) = (0..centres.len()).find(|&c| count[c] > 1) {
                    let names: Vec<String> = g
                        .iter()
                        .filter(|&&i| id[i] == c)
                        .map(|&i| (inp.names)(i))
                        .collect();
                    what.push(format!(
                        "{} at {:.4} ({})",
                        count[c],
                        centres[c],
                        names.join(", ")
                    ));
                }
                what.join(", ")
            }
            None if g.len() != m => "not as many".to_string(),
            None => String::new(),
        };
        let worse = match &bad {
            None => true,
            Some((b, _)) => sizes[*b] == m && sizes[t] != m,
        };
        if !what.is_empty() && worse {
            bad = Some((t, what));
        }
    }
    if let Some((t, what)) = bad {
        let need = match &pos {
            Some((_, centres)) => format!("one {unit} at each of the {} positions", centres.len()),
            None => format!("as many {unit}s"),
        };
        return Err(fmt_err(
            inp.path,
            format!(
                "time step {t} ({}) has {} {unit}s, the others {m}: {what}; every time step needs \
                    {need} (steps told apart by {key}): add the missing {unit}s or remove the extra ones",
                labels[t],
                sizes[t]
            ),
        ));
    }
    // Step times: the earliest time of each step, from the first field that rises.
    let fields: [TimeOf; 3] = [|t| t.trigger, |t| t.acquired, |t| t.content];
    let spacing = fields.iter().find_map(|f| {
        let times: Option<Vec<f64>> = members
            .iter()
            .map(|g| {
                g.iter()
                    .map(|&i| f(&tags[i]))
                    .collect::<Option<Vec<f64>>>()
                    .map(|v| v.into_iter().fold(f64::INFINITY, f64::min))
            })
            .collect();
        let times = times?;
        let (first, last) = (times.first()?, times.last()?);
        let rising = times.windows(2).all(|w| w[1] > w[0]);
        // DICOM times resolve microseconds; rounding drops the f64 noise of clock times.
        let s = ((last - first) / (times.len() - 1).max(1) as f64 * 1e6).round() / 1e6;
        (rising && s.is_finite() && s > 0.0).then_some(s)
    });
    Ok(Some(Steps {
        members,
        key,
        spacing,
    }))
}

/// Checks NumberOfTemporalPositions (`declared`: item name and value, where given) against
/// the steps found.
fn check_declared_steps(
    declared: &[(String, u32)],
    steps: usize,
    key: &str,
    unit: &str,
    path: &Path,
) -> Result<()> {
    let Some((a, na)) = declared.first() else {
        return Ok(());
    };
    if let Some((b, nb)) = declared.iter().find(|(_, n)| n != na) {
        return Err(fmt_err(
            path,
            format!(
                "the {unit}s disagree on NumberOfTemporalPositions (0020,0105): {a} says {na}, {b} \
                    says {nb}; the folder mixes acquisitions: keep one per folder"
            ),
        ));
    }
    if *na as usize != steps {
        return Err(fmt_err(
            path,
            format!(
                "NumberOfTemporalPositions (0020,0105) is {na}, but the {unit}s hold {steps} time \
                    steps (told apart by {key}); time steps are missing or the field is wrong: add the \
                    missing {unit}s"
            ),
        ));
    }
    Ok(())
}

fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// What to read: the files in slice order (a series), or one file's frames in order.
struct Plan {
    header: VolumeHeader,
    /// Files in z order (a series), or the one multi-frame file.
    files: Vec<PathBuf>,
    /// For a multi-frame object: frame indices in z order.
    frame_order: Option<Vec<usize>>,
}

fn plan(path: &Path, opts: &OpenOptions) -> Result<Plan> {
    if path.is_dir() {
        plan_series(path, opts)
    } else {
        plan_object(path, opts)
    }
}

fn plan_series(dir: &Path, opts: &OpenOptions) -> Result<Plan> {
    let files = dicom_files(dir).map_err(|e| VolumeError::io(dir.display().to_string(), e))?;
    if files.is_empty() {
        return Err(fmt_err(
            dir,
            "the folder holds no DICOM files (none has `DICM` at byte 128)",
        ));
    }
    let mut by_series: BTreeMap<String, Vec<Slice>> = BTreeMap::new();
    for f in &files {
        let s = slice_of(f, opts)?;
        by_series.entry(s.series.clone()).or_default().push(s);
    }
    let slices = match &opts.series_uid {
        Some(uid) => by_series.remove(uid).ok_or_else(|| {
            fmt_err(
                dir,
                format!(
                    "no series with SeriesInstanceUID {uid}; the folder holds {}",
                    list_series(&by_series)
                ),
            )
        })?,
        None if by_series.len() > 1 => {
            return Err(fmt_err(
                dir,
                format!(
                    "the folder holds {} series: {}; choose one with --series-uid UID",
                    by_series.len(),
                    list_series(&by_series)
                ),
            ))
        }
        None => by_series.into_values().next().unwrap_or_default(),
    };
    if slices.len() == 1 {
        return plan_object(&slices[0].path, opts);
    }
    let first = &slices[0];
    check_decodable(first)?;
    let (stored, _) = voxel_types(first)?;
    let ref_o = first.orientation.ok_or_else(|| {
        fmt_err(
            &first.path,
            "field `ImageOrientationPatient` is missing; slices cannot be ordered without it",
        )
    })?;
    for s in &slices {
        if s.frames > 1 {
            return Err(fmt_err(
                &s.path,
                format!(
                    "a multi-frame object ({} frames) in a folder of slices; open it on its own",
                    s.frames
                ),
            ));
        }
        let o = s.orientation.ok_or_else(|| {
            fmt_err(
                &s.path,
                "field `ImageOrientationPatient` is missing; slices cannot be ordered without it",
            )
        })?;
        if o.iter()
            .zip(ref_o.iter())
            .any(|(a, b)| (a - b).abs() > ORIENT_TOL)
        {
            return Err(fmt_err(
                dir,
                format!(
                    "mixed orientations: {} has ImageOrientationPatient {:?} but {} has {:?}; \
                     voxmix reads one stack of parallel slices: split the series",
                    file_name(&first.path),
                    ref_o,
                    file_name(&s.path),
                    o
                ),
            ));
        }
        if (s.rows, s.cols) != (first.rows, first.cols) {
            return Err(fmt_err(
                dir,
                format!(
                    "slices of different sizes: {} is {}×{} but {} is {}×{} (columns × rows)",
                    file_name(&first.path),
                    first.cols,
                    first.rows,
                    file_name(&s.path),
                    s.cols,
                    s.rows
                ),
            ));
        }
        if (s.bits, s.signed, s.samples) != (first.bits, first.signed, first.samples) {
            return Err(fmt_err(
                dir,
                format!(
                    "slices with different pixel formats: {} and {} differ in BitsAllocated, \
                     PixelRepresentation or SamplesPerPixel",
                    file_name(&first.path),
                    file_name(&s.path)
                ),
            ));
        }
        let ps_differs = match (s.pixel_spacing, first.pixel_spacing) {
            (Some(a), Some(b)) => a
                .iter()
                .zip(b.iter())
                .any(|(x, y)| (x - y).abs() > SPACING_TOL * y.abs()),
            (None, None) => false,
            _ => true,
        };
        if ps_differs {
            return Err(fmt_err(
                dir,
                format!(
                    "unequal pixel spacing: {} has PixelSpacing {:?} but {} has {:?}",
                    file_name(&first.path),
                    first.pixel_spacing,
                    file_name(&s.path),
                    s.pixel_spacing
                ),
            ));
        }
    }
    let mut pos = Vec::with_capacity(slices.len());
    for s in &slices {
        pos.push(s.position.ok_or_else(|| {
            fmt_err(
                &s.path,
                "field `ImagePositionPatient` is missing; slices cannot be ordered without it",
            )
        })?);
    }
    let names = |i: usize| file_name(&slices[i].path);
    let normal = normal_of(ref_o);
    let along: Vec<f64> = pos.iter().map(|&p| dot(p, normal)).collect();
    let time: Vec<TimeTags> = slices.iter().map(|s| s.time).collect();
    let steps = time_steps(&StepInput {
        tags: &time,
        along: Some(&along),
        fields: SLICE_TIME_FIELDS,
        unit: "slice",
        file_order: false,
        names: &names,
        path: dir,
    })?;
    if let Some(st) = &steps {
        let declared: Vec<(String, u32)> = slices
            .iter()
            .filter_map(|s| Some((file_name(&s.path), s.temporal_positions?)))
            .collect();
        check_declared_steps(&declared, st.members.len(), st.key, "slice", dir)?;
    }
    let groups: Vec<Vec<usize>> = match &steps {
        Some(st) => st.members.clone(),
        None => vec![(0..slices.len()).collect()],
    };
    let mut ordered: Vec<PathBuf> = Vec::with_capacity(slices.len());
    let mut dz = f64::NAN;
    for (t, g) in groups.iter().enumerate() {
        let gpos: Vec<[f64; 3]> = g.iter().map(|&i| pos[i]).collect();
        let gnames = |k: usize| names(g[k]);
        let (order, d) = order_positions(&gpos, normal, &gnames, dir)?;
        if t == 0 {
            dz = d;
        }
        ordered.extend(order.iter().map(|&k| slices[g[k]].path.clone()));
    }
    let nz = groups.first().map_or(0, Vec::len);
    let dz = if dz.is_finite() {
        dz
    } else {
        first
            .slice_gap
            .filter(|g| g.is_finite() && *g > 0.0)
            .unwrap_or(1.0)
    };
    let ps = first.pixel_spacing.unwrap_or([1.0, 1.0]);
    let rescaled = slices.iter().any(|s| s.rescaled);
    let mem = match (rescaled, first.bits) {
        (false, _) => stored,
        (true, 32) => VoxelType::F64,
        (true, _) => VoxelType::F32,
    };
    let shape = match &steps {
        Some(st) => format!(
            "{nz} slices × {} time steps (by {})",
            st.members.len(),
            st.key
        ),
        None => format!("{nz} slices"),
    };
    let header = make_header(
        dir,
        opts,
        [first.cols, first.rows, nz],
        [ps[1], ps[0], dz],
        (stored, mem),
        &ordered,
        format!(
            "{} series {}, {shape}, {}",
            if first.modality.is_empty() {
                "DICOM"
            } else {
                first.modality.as_str()
            },
            first.series,
            transfer_syntax(&first.transfer_syntax).0
        ),
        rescaled,
        steps.as_ref().map(|st| (st.members.len(), st.spacing)),
    )?;
    Ok(Plan {
        header,
        files: ordered,
        frame_order: None,
    })
}

fn list_series(m: &BTreeMap<String, Vec<Slice>>) -> String {
    m.iter()
        .map(|(k, v)| format!("{k} ({} files)", v.len()))
        .collect::<Vec<_>>()
        .join(", ")
}

#[allow(clippy::too_many_arguments)]
fn make_header(
    path: &Path,
    opts: &OpenOptions,
    dims: [usize; 3],
    spacing: [f64; 3],
    (stored, mem): (VoxelType, VoxelType),
    files: &[PathBuf],
    detail: String,
    rescaled: bool,
    time: Option<(usize, Option<f64>)>,
) -> Result<VolumeHeader> {
    let steps = time.map_or(1, |(t, _)| t);
    checked_bytes(
        path,
        "Rows/Columns/frames",
        &[dims[0], dims[1], dims[2], steps],
        stored.size(),
    )?;
    let spacing = match opts.spacing {
        Some(s) => check_spacing(path, "spacing (options)", s)?,
        None => check_spacing(path, "PixelSpacing / slice positions", spacing)?,
    };
    Ok(VolumeHeader {
        path: path.to_path_buf(),
        format: FileFormat::Dicom,
        dims,
        steps,
        spacing,
        stored_type: stored,
        voxel_type: mem,
        endian: Endian::Little,
        encoding: Encoding::Dicom,
        sources: files.iter().map(|f| DataSource::at(f, 0)).collect(),
        scaling: None,
        field: None,
        time_spacing: time.and_then(|(_, s)| s).map(|s| TimeSpacing {
            value: s,
            seconds: Some(s),
        }),
        detail: Some(detail + if rescaled { ", rescaled" } else { "" }),
    })
}

fn plan_object(path: &Path, opts: &OpenOptions) -> Result<Plan> {
    let s = slice_of(path, opts)?;
    check_decodable(&s)?;
    let types = voxel_types(&s)?;
    let obj = read_object(path, opts, true)?;
    let items = obj
        .get(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE)
        .and_then(|e| e.items())
        .filter(|items| items.len() == s.frames);
    // Per-frame positions, when every frame has one.
    let per_frame: Option<Vec<[f64; 3]>> = items.and_then(|items| {
        items
            .iter()
            .map(|it| {
                floats(
                    first_item(it, tags::PLANE_POSITION_SEQUENCE)?,
                    tags::IMAGE_POSITION_PATIENT,
                )
                .filter(|v| v.len() == 3 && v.iter().all(|x| x.is_finite()))
                .map(|v| [v[0], v[1], v[2]])
            })
            .collect()
    });
    let names = |i: usize| format!("frame {}", i + 1);
    let placed = match (&per_frame, s.orientation) {
        (Some(pos), Some(o)) if s.frames > 1 => Some((pos, normal_of(o))),
        _ => None,
    };
    let time: Vec<TimeTags> = match items {
        Some(items) => items.iter().map(frame_time).collect(),
        None => vec![TimeTags::default(); s.frames],
    };
    let along: Option<Vec<f64>> = placed.map(|(pos, n)| pos.iter().map(|&p| dot(p, n)).collect());
    let steps = if s.frames > 1 {
        time_steps(&StepInput {
            tags: &time,
            along: along.as_deref(),
            fields: FRAME_TIME_FIELDS,
            unit: "frame",
            file_order: true,
            names: &names,
            path,
        })?
    } else {
        None
    };
    if let Some(st) = &steps {
        let declared: Vec<(String, u32)> = s
            .temporal_positions
            .map(|n| ("the object".to_string(), n))
            .into_iter()
            .collect();
        check_declared_steps(&declared, st.members.len(), st.key, "frame", path)?;
    }
    let groups: Vec<Vec<usize>> = match &steps {
        Some(st) => st.members.clone(),
        None => vec![(0..s.frames).collect()],
    };
    let mut order: Vec<usize> = Vec::with_capacity(s.frames);
    let mut dz = f64::NAN;
    for (t, g) in groups.iter().enumerate() {
        match placed {
            Some((pos, n)) => {
                let gpos: Vec<[f64; 3]> = g.iter().map(|&i| pos[i]).collect();
                let gnames = |k: usize| names(g[k]);
                let (o, d) = order_positions(&gpos, n, &gnames, path)?;
                if t == 0 {
                    dz = d;
                }
                order.extend(o.iter().map(|&k| g[k]));
            }
            None => order.extend_from_slice(g),
        }
    }
    let nz = groups.first().map_or(0, Vec::len);
    let dz = if dz.is_finite() {
        dz
    } else {
        s.slice_gap
            .filter(|g| g.is_finite() && *g > 0.0)
            .unwrap_or(1.0)
    };
    let ps = s.pixel_spacing.unwrap_or([1.0, 1.0]);
    let header = make_header(
        path,
        opts,
        [s.cols, s.rows, nz],
        [ps[1], ps[0], dz],
        types,
        &[path.to_path_buf()],
        format!(
            "{} object, {} frame(s){}{}, {}",
            if s.modality.is_empty() {
                "DICOM"
            } else {
                s.modality.as_str()
            },
            s.frames,
            match &steps {
                Some(st) => format!(" = {nz} × {} time steps (by {})", st.members.len(), st.key),
                None => String::new(),
            },
            if per_frame.is_some() {
                " ordered by position"
            } else {
                " in file order"
            },
            transfer_syntax(&s.transfer_syntax).0
        ),
        s.rescaled,
        steps.as_ref().map(|st| (st.members.len(), st.spacing)),
    )?;
    Ok(Plan {
        header,
        files: vec![path.to_path_buf()],
        frame_order: Some(order),
    })
}

/// Reads the header of a DICOM folder (series) or file.
pub(crate) fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    Ok(plan(path, opts)?.header)
}

/// Loads the voxels described by a header from [`probe`] (re-reading the headers).
pub(crate) fn load(h: &VolumeHeader, opts: &OpenOptions) -> Result<VoxelData> {
    let p = plan(&h.path, opts)?;
    let [nx, ny, nz] = p.header.dims;
    let per = nx * ny;
    // Slices of all steps, step after step.
    let nz = nz * p.header.steps;
    // Decoded values are gathered as f64, then converted: both copies count.
    let peak = (per as u64)
        .saturating_mul(nz as u64)
        .saturating_mul(8 + p.header.voxel_type.size() as u64);
    if peak > opts.max_bytes {
        return Err(VolumeError::TooLarge {
            path: h.path.display().to_string(),
            needed: peak,
            limit: opts.max_bytes,
        });
    }
    let mut values: Vec<f64> = Vec::with_capacity(per * nz);
    for f in &p.files {
        let obj = read_object(f, opts, false)?;
        let decoded = obj.decode_pixel_data().map_err(|e| {
            fmt_err(
                f,
                format!(
                    "cannot decode the pixel data ({}); the file is damaged or its transfer syntax unsupported",
                    one_line(&e.to_string())
                ),
            )
        })?;
        // dicom-pixeldata asserts on these instead of returning an error.
        let bits = decoded.bits_stored();
        if bits == 0 || bits > 32 || bits > decoded.bits_allocated() {
            return Err(fmt_err(
                f,
                format!(
                    "Bits Stored (0028,0101) is {bits} with Bits Allocated {}; it must be 1 to 32 and at most Bits Allocated: the file is damaged",
                    decoded.bits_allocated()
                ),
            ));
        }
        let v: Vec<f64> = decoded.to_vec().map_err(|e| {
            fmt_err(
                f,
                format!(
                    "cannot convert the pixel data ({})",
                    one_line(&e.to_string())
                ),
            )
        })?;
        let frames = p.frame_order.as_ref().map_or(1, Vec::len);
        if v.len() != per * frames {
            return Err(fmt_err(
                f,
                format!(
                    "the pixel data hold {} values, Rows × Columns × frames need {}; the file is damaged",
                    v.len(),
                    per * frames
                ),
            ));
        }
        match &p.frame_order {
            Some(order) => {
                for &k in order {
                    values.extend_from_slice(&v[k * per..(k + 1) * per]);
                }
            }
            None => values.extend_from_slice(&v),
        }
    }
    Ok(convert(values, p.header.voxel_type))
}

fn convert(v: Vec<f64>, to: VoxelType) -> VoxelData {
    match to {
        VoxelType::U8 => VoxelData::U8(v.into_iter().map(|x| x as u8).collect()),
        VoxelType::I8 => VoxelData::I8(v.into_iter().map(|x| x as i8).collect()),
        VoxelType::U16 => VoxelData::U16(v.into_iter().map(|x| x as u16).collect()),
        VoxelType::I16 => VoxelData::I16(v.into_iter().map(|x| x as i16).collect()),
        VoxelType::U32 => VoxelData::U32(v.into_iter().map(|x| x as u32).collect()),
        VoxelType::I32 => VoxelData::I32(v.into_iter().map(|x| x as i32).collect()),
        VoxelType::F32 => VoxelData::F32(v.into_iter().map(|x| x as f32).collect()),
        VoxelType::F64 => VoxelData::F64(v),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_order_and_gaps() {
        let p = Path::new("d");
        let names = |i: usize| format!("s{i}");
        let z = |v: &[f64]| v.iter().map(|&z| [0.0, 0.0, z]).collect::<Vec<_>>();
        let (o, dz) = order_positions(&z(&[4.0, 0.0, 2.0]), [0.0, 0.0, 1.0], &names, p)
            .ok()
            .unwrap_or_default();
        assert_eq!(o, vec![1, 2, 0]);
        assert!((dz - 2.0).abs() < 1e-12);
        let gap = order_positions(&z(&[0.0, 2.0, 6.0, 8.0]), [0.0, 0.0, 1.0], &names, p)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            gap.contains("a gap") && gap.contains("1 slice(s) missing"),
            "{gap}"
        );
        let uneq = order_positions(&z(&[0.0, 2.0, 4.5, 6.5]), [0.0, 0.0, 1.0], &names, p)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(uneq.contains("unequal slice spacing"), "{uneq}");
        let dup = order_positions(&z(&[0.0, 2.0, 2.0]), [0.0, 0.0, 1.0], &names, p)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(dup.contains("same position"), "{dup}");
    }

    #[test]
    fn length_walker_refuses_overlong_elements() {
        let mut f = vec![0u8; 128];
        f.extend_from_slice(b"DICM");
        // (0002,0010) UI, length 20: explicit VR little endian.
        f.extend_from_slice(&[2, 0, 0x10, 0, b'U', b'I', 20, 0]);
        f.extend_from_slice(b"1.2.840.10008.1.2.1\0");
        // (0010,0010) PN, length 4.
        f.extend_from_slice(&[0x10, 0, 0x10, 0, b'P', b'N', 4, 0]);
        f.extend_from_slice(b"A^B ");
        assert_eq!(check_lengths(&f), Ok(()));
        // (7FE0,0010) OW claiming 4 GiB.
        let mut bad = f.clone();
        bad.extend_from_slice(&[
            0xE0, 0x7F, 0x10, 0, b'O', b'W', 0, 0, 0xFE, 0xFF, 0xFF, 0xFF,
        ]);
        let e = check_lengths(&bad).err().unwrap_or_default();
        assert!(e.contains("(7FE0,0010)") && e.contains("declares"), "{e}");
        assert!(check_lengths(b"short").is_err());
    }

    #[test]
    fn dicom_times() {
        assert_eq!(parse_tm("120000"), Some(43200.0));
        assert_eq!(parse_tm("120000.250000 "), Some(43200.25));
        assert_eq!(parse_tm("1201"), Some(43260.0));
        assert_eq!(parse_tm("12:01:02.5"), Some(43262.5));
        for bad in ["", "1", "12x000", "250000", "126000", "120000.5a"] {
            assert_eq!(parse_tm(bad), None, "{bad}");
        }
        assert_eq!(parse_dt("19700102"), Some(86400.0));
        assert_eq!(parse_dt("20000101120000.4+0100"), Some(946_728_000.4));
        assert_eq!(parse_dt("2000130112"), None);
        assert_eq!(
            days_from_civil(2000, 3, 1) - days_from_civil(2000, 2, 28),
            2
        );
    }

    #[test]
    fn repeated_positions_group() {
        let (id, centres) = positions_of(&[6.0, 0.0, 3.0, 0.0, 6.0, 3.0 + 1e-6]);
        assert_eq!(id, vec![2, 0, 1, 0, 2, 1]);
        assert_eq!(centres, vec![0.0, 3.0, 6.0]);
        assert_eq!(mode(&[3, 2, 3]), 3);
        assert_eq!(mode(&[2, 3]), 3);
    }

    #[test]
    fn normal_is_row_cross_column() {
        let n = normal_of([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        assert_eq!(n, [0.0, 0.0, 1.0]);
    }
}
