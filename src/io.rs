//! File output shared by every writer: atomic writes (a model, image or table is either
//! complete or absent) and NumPy `.npy` encoding.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically: to a temporary file in the same folder, flushed and
/// synced, then renamed over `path`. A crash or error never leaves a partial file behind.
///
/// # Errors
/// Any I/O error, with the path in the message.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("cannot create a temporary file in {}: {e}", dir.display()),
        )
    })?;
    tmp.write_all(bytes)?;
    // Temporary files are created private (0600); a written result is an ordinary file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| {
        std::io::Error::new(
            e.error.kind(),
            format!("cannot write {}: {}", path.display(), e.error),
        )
    })?;
    Ok(())
}

/// NumPy `.npy` (format 1.0) bytes of a C-order little-endian float32 array of `shape`
/// (`values.len()` must equal the product of `shape`).
pub fn npy_f32_bytes(shape: &[usize], values: impl ExactSizeIterator<Item = f32>) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Magic (6) + version (2) + header length (2) + dict + padding + '\n' ≡ 0 mod 64.
    let unpadded = 10 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let header = format!("{dict}{}\n", " ".repeat(pad));
    let mut out = Vec::with_capacity(10 + header.len() + values.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes a float32 `.npy` file atomically (see [`npy_f32_bytes`]).
///
/// # Errors
/// Any I/O error, with the path in the message.
pub fn write_npy_f32(
    path: &Path,
    shape: &[usize],
    values: impl ExactSizeIterator<Item = f32>,
) -> std::io::Result<()> {
    write_atomic(path, &npy_f32_bytes(shape, values))
}

#[cfg(test)]
mod tests {
    #[test]
    fn npy_header_is_padded_to_64_bytes_and_holds_the_shape() {
        let b = super::npy_f32_bytes(&[3, 2], [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0].into_iter());
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + hl]).expect("ascii header");
        assert!(header.contains("'shape': (3, 2)"), "{header}");
        assert!(header.ends_with('\n'));
        assert_eq!(b.len(), 10 + hl + 24);
        let last = &b[10 + hl + 20..];
        assert_eq!(
            f32::from_le_bytes([last[0], last[1], last[2], last[3]]),
            6.0
        );
        let one = super::npy_f32_bytes(&[4], [0.0f32; 4].into_iter());
        let hl1 = u16::from_le_bytes([one[8], one[9]]) as usize;
        assert!(std::str::from_utf8(&one[10..10 + hl1])
            .expect("ascii")
            .contains("(4,)"));
    }
}
