//! Command-line entry points of the data layer (`surgwam synth`, `surgwam data ...`).

use std::path::PathBuf;

use clap::{Args, Subcommand};

/// Write a synthetic benchmark in the SurgWMBench final layout.
#[derive(Debug, Args)]
pub struct SynthArgs {
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 1000)]
    pub clips: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Walk a dataset and report every problem with its file and field.
    Check { dir: PathBuf },
}

pub fn run_synth(_args: SynthArgs) -> anyhow::Result<()> {
    anyhow::bail!("synth is not implemented yet")
}

pub fn run_data(_cmd: DataCommand) -> anyhow::Result<()> {
    anyhow::bail!("data commands are not implemented yet")
}
