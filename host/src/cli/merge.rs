//! `must merge`: join the shards of a sharded `collect`, `eval` or `regress` into what the
//! unsharded run writes. What the folders hold says which: a dataset (`dataset.json`), or
//! an `eval` or a `regress` report (`report.json`).

use std::path::PathBuf;
use std::process::ExitCode;

use crate::regress::RegressReport;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Where the whole run's dataset or report goes (a dataset folder must not exist).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The shard folders, in any order; each shard of the run exactly once.
    #[arg(value_name = "DIR", required = true)]
    pub shards: Vec<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let first = &args.shards[0];
    if first.join(crate::dataset::MANIFEST).exists() {
        let n = crate::dataset::merge(&args.shards, &args.out)?;
        println!(
            "merged {} shards into {} ({n} episodes)",
            args.shards.len(),
            args.out.display()
        );
        return Ok(ExitCode::SUCCESS);
    }
    if crate::shard::read_report(first)?.get("policy").is_some() {
        let whole = crate::eval::merge_folders(&args.shards, &args.out)?;
        // The whole run's exit status: episodes lost to plugin faults say so, as eval does.
        let faults = whole.plugin_faults
            + whole
                .baselines
                .iter()
                .map(|b| b.plugin_faults)
                .sum::<usize>();
        return Ok(crate::eval::fault_status(faults));
    }
    let whole = RegressReport::merge_folders(&args.shards, &args.out)?;
    let status = whole.print();
    println!("wrote {}", args.out.join("report.json").display());
    Ok(status)
}
