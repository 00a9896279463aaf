//! Helpers shared by the text-header parsers (NRRD, MetaImage, VTK): bounded line reading
//! with UTF-8 checks and offset tracking, number lists, and data-file name patterns.
//!
//! Every read is bounded: a binary file given by mistake yields an error after at most
//! [`MAX_HEADER_BYTES`], never an unbounded allocation.

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use super::{Result, VolumeError};

/// Longest text header accepted (NRRD `content:` lines can be long, but not this long).
pub(crate) const MAX_HEADER_BYTES: u64 = 1 << 20;

/// Line reader over a file that knows the byte offset after each line.
pub(crate) struct HeaderLines {
    reader: BufReader<File>,
    path: PathBuf,
    /// Byte offset of the next unread byte.
    pos: u64,
    /// Header bytes read so far (skips excluded).
    text_bytes: u64,
    /// 1-based number of the last line returned.
    pub line_no: usize,
    /// File length in bytes.
    pub file_len: u64,
}

impl HeaderLines {
    /// Opens `path` at offset 0.
    pub(crate) fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| VolumeError::io(path.display().to_string(), e))?;
        let file_len = file
            .metadata()
            .map_err(|e| VolumeError::io(path.display().to_string(), e))?
            .len();
        Ok(Self {
            reader: BufReader::new(file),
            path: path.to_path_buf(),
            pos: 0,
            text_bytes: 0,
            line_no: 0,
            file_len,
        })
    }

    /// Path for messages.
    pub(crate) fn name(&self) -> String {
        self.path.display().to_string()
    }

    /// Byte offset just after the last line returned (or skip).
    pub(crate) fn pos(&self) -> u64 {
        self.pos
    }

    /// The next line without its `\n` / `\r\n`, or `None` at end of file.
    ///
    /// # Errors
    /// I/O errors; a header longer than [`MAX_HEADER_BYTES`]; a line that is not UTF-8.
    pub(crate) fn next_line(&mut self) -> Result<Option<String>> {
        let budget = MAX_HEADER_BYTES.saturating_sub(self.text_bytes);
        let mut buf = Vec::new();
        let n = (&mut self.reader)
            .take(budget + 1)
            .read_until(b'\n', &mut buf)
            .map_err(|e| VolumeError::io(self.name(), e))?;
        if n == 0 {
            return Ok(None);
        }
        self.pos += n as u64;
        self.text_bytes += n as u64;
        self.line_no += 1;
        if self.text_bytes > MAX_HEADER_BYTES {
            return Err(VolumeError::format(
                self.name(),
                format!(
                    "the text header is longer than {MAX_HEADER_BYTES} bytes without ending; \
                     this is not a header of the format its name says (or it is damaged)"
                ),
            ));
        }
        if buf.last() == Some(&b'\n') {
            buf.pop();
            if buf.last() == Some(&b'\r') {
                buf.pop();
            }
        }
        String::from_utf8(buf).map(Some).map_err(|_| {
            VolumeError::format(
                self.name(),
                format!(
                    "header line {} is not UTF-8 text; the header is damaged, or this is a \
                     binary file with the wrong name",
                    self.line_no
                ),
            )
        })
    }

    /// Skips `count` whitespace-separated tokens (ASCII data of a section not wanted),
    /// streaming: neither the header budget nor line lengths limit it.
    pub(crate) fn skip_tokens(&mut self, count: u64, what: &str) -> Result<()> {
        let mut left = count;
        let mut in_tok = false;
        let name = self.name();
        while left > 0 {
            let buf = self
                .reader
                .fill_buf()
                .map_err(|e| VolumeError::io(name.clone(), e))?;
            if buf.is_empty() {
                if in_tok {
                    left -= 1;
                }
                if left == 0 {
                    break;
                }
                return Err(VolumeError::format(
                    name,
                    format!("{what}: the file ends {left} values before the section does; it is truncated"),
                ));
            }
            let mut used = 0;
            for &b in buf {
                used += 1;
                if b.is_ascii_whitespace() {
                    if in_tok {
                        in_tok = false;
                        left -= 1;
                        if left == 0 {
                            break;
                        }
                    }
                } else {
                    in_tok = true;
                }
            }
            self.reader.consume(used);
            self.pos += used as u64;
        }
        Ok(())
    }

    /// Skips `n` bytes (binary data of a section not wanted), refusing to pass the end.
    pub(crate) fn skip(&mut self, n: u64, what: &str) -> Result<()> {
        let remaining = self.file_len.saturating_sub(self.pos);
        if n > remaining {
            return Err(VolumeError::format(
                self.name(),
                format!(
                    "{what} needs {n} bytes but only {remaining} remain; the file is truncated"
                ),
            ));
        }
        let delta = i64::try_from(n)
            .map_err(|_| VolumeError::format(self.name(), format!("{what} is too large")))?;
        self.reader
            .seek_relative(delta)
            .map_err(|e| VolumeError::io(self.name(), e))?;
        self.pos += n;
        Ok(())
    }
}

/// Parses `value` as exactly `n` positive integers (a `sizes`-like field).
pub(crate) fn parse_dims(
    path: &Path,
    field: &str,
    value: &str,
    n: usize,
    hint: &str,
) -> Result<Vec<usize>> {
    let bad = || {
        VolumeError::format(
            path.display().to_string(),
            format!(
                "field `{field}`: expected {n} positive integers, got `{}`; {hint}",
                value.trim()
            ),
        )
    };
    let toks: Vec<&str> = value.split_whitespace().collect();
    if toks.len() != n {
        return Err(bad());
    }
    toks.iter()
        .map(|t| t.parse::<usize>().ok().filter(|&d| d > 0).ok_or_else(bad))
        .collect()
}

/// Parses `value` as exactly `n` numbers (`nan` allowed; checked later).
pub(crate) fn parse_floats(path: &Path, field: &str, value: &str, n: usize) -> Result<Vec<f64>> {
    let bad = || {
        VolumeError::format(
            path.display().to_string(),
            format!(
                "field `{field}`: expected {n} numbers, got `{}`",
                value.trim()
            ),
        )
    };
    let toks: Vec<&str> = value.split_whitespace().collect();
    if toks.len() < n {
        return Err(bad());
    }
    toks.iter()
        .take(n)
        .map(|t| t.parse::<f64>().map_err(|_| bad()))
        .collect()
}

/// Expands a printf-style data-file pattern `name%03d.raw min max step` (NRRD, MetaImage)
/// into file names. Returns `None` when `value` is not such a pattern.
pub(crate) fn expand_pattern(path: &Path, field: &str, value: &str) -> Result<Option<Vec<String>>> {
    let toks: Vec<&str> = value.split_whitespace().collect();
    let Some(fmt) = toks.first() else {
        return Ok(None);
    };
    if !fmt.contains('%') {
        return Ok(None);
    }
    let bad = |why: &str| {
        VolumeError::format(
            path.display().to_string(),
            format!(
                "field `{field}`: `{}` {why}; a file pattern is `name%d.raw <min> <max> <step>`",
                value.trim()
            ),
        )
    };
    if toks.len() < 4 {
        return Err(bad("lacks min, max and step"));
    }
    let num = |t: &str| {
        t.parse::<i64>()
            .map(i128::from)
            .map_err(|_| bad("has a non-integer min, max or step"))
    };
    let (lo, hi, step) = (num(toks[1])?, num(toks[2])?, num(toks[3])?);
    if step == 0 || (hi - lo).signum() * step.signum() < 0 {
        return Err(bad("has a step that never reaches max"));
    }
    let count = (hi - lo) / step + 1;
    if count > 1_000_000 {
        return Err(bad("names more than a million files"));
    }
    // Split the format at its single %[0][width]d conversion.
    let p = fmt.find('%').ok_or_else(|| bad("has no % conversion"))?;
    let rest = &fmt[p + 1..];
    let spec_len = rest
        .find(|c: char| !c.is_ascii_digit())
        .ok_or_else(|| bad("has an incomplete % conversion"))?;
    let conv = rest.as_bytes()[spec_len];
    if !matches!(conv, b'd' | b'i' | b'u') {
        return Err(bad("has a % conversion other than %d"));
    }
    let width_spec = &rest[..spec_len];
    let zero = width_spec.starts_with('0');
    let width: usize = if width_spec.is_empty() {
        0
    } else {
        width_spec.parse().map_err(|_| bad("has a bad width"))?
    };
    let (head, tail) = (&fmt[..p], &rest[spec_len + 1..]);
    if tail.contains('%') {
        return Err(bad("has more than one % conversion"));
    }
    let mut names = Vec::new();
    let mut i = lo;
    for _ in 0..count {
        let n = if zero {
            format!("{i:0width$}")
        } else {
            format!("{i:width$}")
        };
        names.push(format!("{head}{n}{tail}"));
        i += step;
    }
    Ok(Some(names))
}

/// Resolves a data file named in the header at `header`: relative names are relative to
/// the header's folder.
pub(crate) fn resolve_relative(header: &Path, name: &str) -> PathBuf {
    let p = Path::new(name);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        header.parent().unwrap_or_else(|| Path::new("")).join(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_expands_like_printf() {
        let p = Path::new("h.nhdr");
        let v = expand_pattern(p, "data file", "quarter.%d 1 3 1")
            .ok()
            .flatten();
        assert_eq!(
            v,
            Some(vec![
                "quarter.1".into(),
                "quarter.2".into(),
                "quarter.3".into()
            ])
        );
        let v = expand_pattern(p, "data file", "s%03d.raw 10 6 -2")
            .ok()
            .flatten();
        assert_eq!(
            v,
            Some(vec![
                "s010.raw".into(),
                "s008.raw".into(),
                "s006.raw".into()
            ])
        );
        assert!(expand_pattern(p, "f", "plain.raw").ok().flatten().is_none());
        assert!(expand_pattern(p, "f", "a%d 1 5 -1").is_err());
        assert!(expand_pattern(p, "f", "a%d 1 5").is_err());
        assert!(expand_pattern(p, "f", "a%s 1 5 1").is_err());
        assert!(expand_pattern(p, "f", "a%d%d 1 5 1").is_err());
        assert!(expand_pattern(p, "f", "a% 1 5 1").is_err());
        let extreme = "a%d -9223372036854775808 9223372036854775807 1";
        assert!(expand_pattern(p, "f", extreme).is_err());
        let v = expand_pattern(p, "f", "a%d 9223372036854775807 9223372036854775806 -1")
            .ok()
            .flatten();
        assert_eq!(v.map(|v| v.len()), Some(2));
    }

    #[test]
    fn dims_parse_and_message() {
        let p = Path::new("tooth.nhdr");
        assert_eq!(
            parse_dims(p, "sizes", "103 94 161", 3, "").ok(),
            Some(vec![103, 94, 161])
        );
        let e = parse_dims(p, "sizes", "103 94", 3, "a 3D volume needs x y z")
            .err()
            .map(|e| e.to_string());
        assert_eq!(
            e.as_deref(),
            Some("tooth.nhdr: field `sizes`: expected 3 positive integers, got `103 94`; a 3D volume needs x y z")
        );
        assert!(parse_dims(p, "sizes", "1 0 1", 3, "").is_err());
        assert!(parse_dims(p, "sizes", "1 -2 1", 3, "").is_err());
    }
}
