//! Running the `voxmix` binary from the tests: the renders that check a fitted model or a
//! fitted series draws, with validation on.

use std::ffi::OsStr;
use std::path::Path;
use std::process::{Command, Output};

/// The binary under test.
pub fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

/// Asserts a successful run (stderr in the message) and returns stderr.
pub fn succeeded(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    err
}

/// `voxmix --validation render INPUT --model MODEL` at `size` into `png`: succeeds and writes it.
pub fn render_model(input: impl AsRef<OsStr>, model: &Path, size: [u32; 2], png: &Path) {
    let out = voxmix()
        .args(["--validation", "render"])
        .arg(input)
        .arg("--model")
        .arg(model)
        .arg("--width")
        .arg(size[0].to_string())
        .arg("--height")
        .arg(size[1].to_string())
        .arg("-o")
        .arg(png)
        .output()
        .expect("run render");
    succeeded(&out);
    assert!(png.exists(), "{} not written", png.display());
}

/// `voxmix --validation series render SERIES --models MODELS` into `frames`: succeeds and
/// writes frame `last`.
pub fn render_series(series: &Path, models: &Path, frames: &Path, last: usize) {
    let out = voxmix()
        .args(["--validation", "series", "render"])
        .arg(series)
        .arg("--models")
        .arg(models)
        .args(["--width", "40", "--height", "32", "-o"])
        .arg(frames)
        .output()
        .expect("run series render");
    succeeded(&out);
    assert!(frames.join(format!("frame_{last:03}.png")).exists());
}
