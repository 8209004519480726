//! `must inspect`: check a dataset end to end and summarise it.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::dataset::Dataset;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset folder made by `must collect`.
    pub dir: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let ds = Dataset::open(&args.dir)?;
    let m = &ds.manifest;
    let mut steps = 0;
    for i in 0..m.episodes.len() {
        steps += ds.episode(i)?.actions.len();
    }
    let skills: Vec<String> = m
        .skills
        .iter()
        .map(|s| format!("{} {} (M={})", s.name, s.version, s.max_execution))
        .collect();
    println!(
        "dataset {} ({} v{})",
        args.dir.display(),
        m.format,
        m.format_version
    );
    println!("  cell     {}", m.cell_version);
    println!("  task     {} (seed {})", m.task, m.seed);
    println!("  skills   {}", skills.join(", "));
    println!(
        "  episodes {} with {steps} steps, images every {} steps",
        m.episodes.len(),
        m.obs_stride
    );
    let redos = m.episodes.iter().filter(|e| e.redo).count();
    if redos > 0 {
        println!("  redos    {redos} of them world-change redos of the last skill");
    }
    Ok(ExitCode::SUCCESS)
}
