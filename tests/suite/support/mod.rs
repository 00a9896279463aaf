//! Test support shared by every test file: the GPU with validation ([`gpu`]), writers for
//! every volume format ([`formats`]), synthetic volumes ([`volumes`]), model and mixture
//! builders ([`models`]), runs of the binary ([`cli`]), and the repository's test data
//! ([`data`], [`headsq`]).
//!
//! The suite binary compiles it once; each test module uses a part of it.
#![allow(dead_code)]

pub mod cli;
pub mod formats;
pub mod gpu;
pub mod models;
pub mod volumes;

#[allow(unused_imports)] // only the GPU tests call them
pub use gpu::{assert_clean, gpu};

use std::path::{Path, PathBuf};

/// Path of a file in the repository's test data (`tests/data/`, see its README for origins and
/// licenses); panics with a clear message when it is missing.
pub fn data(rel: &str) -> PathBuf {
    let p = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data")).join(rel);
    assert!(p.exists(), "test data file missing: {}", p.display());
    p
}

/// The shipped default dataset, the CT head `tests/data/headsq.nrrd` (64 × 64 × 93 int16,
/// spacing 3.2 × 3.2 × 1.5), as a command-line argument.
pub const HEADSQ: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/headsq.nrrd");

/// [`HEADSQ`] as a path.
pub fn headsq() -> PathBuf {
    PathBuf::from(HEADSQ)
}
