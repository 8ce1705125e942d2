//! `surgwam eval` without its flags: evaluate (or merge shards), write every output file, print the
//! tables. Conventions and output schemas: docs/EVALUATION.md; metric definitions: docs/METRICS.md.

use std::path::{Path, PathBuf};

use super::settings::EvalSettings;

/// Runs the evaluation on `device`, writes every output file under `out` and prints the tables.
pub fn run(settings: &EvalSettings, out: &Path, device: &candle_core::Device) -> anyhow::Result<()> {
    let eval = super::run::evaluate(settings, out, device)?;
    report(&eval, out)
}

/// Merges the outputs of `surgwam eval --shard I/N` in `shards`, writes every output file under `out`
/// and prints the tables.
pub fn merge(shards: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    let eval = super::shard::merge(shards)?;
    eprintln!(
        "merged {} shards ({} clips); figures are not merged: each is in the output of the shard that held its clip",
        shards.len(),
        eval.clips.len()
    );
    report(&eval, out)
}

fn report(eval: &super::results::Evaluation, out: &std::path::Path) -> anyhow::Result<()> {
    let written = super::outputs::write_all(eval, out)?;
    print!("{}", super::table::render_text(eval));
    println!();
    for p in written {
        eprintln!("wrote {}", p.display());
    }
    eprintln!(
        "evaluated {} clips in {:.1} s ({:.2} s per clip)",
        eval.clips.len(),
        eval.wall_s,
        eval.wall_s / eval.clips.len().max(1) as f64
    );
    Ok(())
}
