//! `must collect`: expert demonstrations of a task, recorded into a dataset.

use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task file (TOML).
    #[arg(long, value_name = "FILE")]
    pub task: PathBuf,
    /// Episodes to record.
    #[arg(long)]
    pub episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output dataset folder.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

pub fn run(_args: Args) -> anyhow::Result<ExitCode> {
    anyhow::bail!("collect: not built yet")
}
