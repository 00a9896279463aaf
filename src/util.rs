//! Small shared helpers: atomic file writes (a model or image is either complete or absent).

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

/// The peak resident set size of this process so far (`VmHWM` of `/proc/self/status`), in
/// bytes; `None` where the kernel does not report it (not Linux). The series commands record it
/// after every step so that a run shows its memory stays O(one step) as the series grows.
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line
        .trim_start_matches("VmHWM:")
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

#[cfg(test)]
mod tests {
    #[test]
    fn peak_rss_grows_with_a_touched_allocation() {
        let before = super::peak_rss_bytes().expect("Linux reports VmHWM");
        // Touch 64 MiB so it is resident; the high-water mark must cover it.
        let v = vec![1u8; 64 << 20];
        let after = super::peak_rss_bytes().expect("VmHWM");
        assert!(v.iter().map(|&b| b as u64).sum::<u64>() == 64 << 20);
        assert!(after >= before && after >= 64 << 20, "{before} → {after}");
    }
}
