//! `voxmix edit`: apply an edit list (ETF operations, `docs/edits.md`) to a model file.

use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::Args;

/// `voxmix edit`.
#[derive(Args, Debug)]
pub struct EditArgs {
    /// The model to edit.
    pub model: PathBuf,
    /// The edit list (format "voxmix-edits").
    pub edits: PathBuf,
    /// Output model.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// `voxmix edit`.
pub(crate) fn run(a: &EditArgs) -> Result<()> {
    let m = voxmix::gmm::model::Model::load(&a.model)?;
    let list = voxmix::explore::edits::EditList::load(&a.edits)?;
    let (out, _undo) = voxmix::explore::edits::apply(&m, &list)
        .with_context(|| format!("applying {} to {}", a.edits.display(), a.model.display()))?;
    out.save(&a.output)?;
    println!(
        "{}: {} edit(s) applied, {} -> {} components -> {}",
        a.model.display(),
        list.edits.len(),
        m.components.len(),
        out.components.len(),
        a.output.display()
    );
    Ok(())
}
