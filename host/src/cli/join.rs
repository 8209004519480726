//! `must join`: datasets of different tasks as one dataset to train on, their skills
//! united (e.g. pick-n-pack beside multi-sequence pick-n-pack).

use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The joined dataset's folder (must not exist).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Whole datasets made by `must collect` (or `must merge`), two or more.
    #[arg(value_name = "DIR", required = true)]
    pub data: Vec<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let n = crate::dataset::join(&args.data, &args.out)?;
    println!(
        "joined {} datasets into {} ({n} episodes)",
        args.data.len(),
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
