//! `must merge`: join the shards of a sharded `collect`, `eval` or `regress` into what the
//! unsharded run writes. What the folders hold says which: a dataset (`dataset.json`), or
//! an `eval` or a `regress` report (`report.json`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::eval::{Report, merge_reports};
use crate::fsutil::create_dir;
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
    let json = read_report(first)?;
    if json.get("policy").is_some() {
        let parts = args
            .shards
            .iter()
            .map(|d| Ok((parse::<Report>(d)?, d.display().to_string())))
            .collect::<anyhow::Result<Vec<_>>>()?;
        // A shard that stopped holds only the episodes it finished: the whole run's report
        // cannot be made of it until it is resumed.
        for (report, name) in &parts {
            if let Some(why) = &report.stopped {
                anyhow::bail!(
                    "{name}: this shard stopped before its last episode ({why}); finish it with `eval --resume`, then merge"
                );
            }
        }
        let whole = merge_reports(&parts)?;
        create_dir(&args.out)?;
        copy_plots(&args.shards, &args.out)?;
        crate::eval::write_report(&whole, &args.out)?;
        // The whole run's exit status: episodes lost to plugin faults say so, as eval does.
        let faults = whole.plugin_faults
            + whole
                .baselines
                .iter()
                .map(|b| b.plugin_faults)
                .sum::<usize>();
        if faults > 0 {
            return Ok(crate::eval::fault_status(faults));
        }
        return Ok(ExitCode::SUCCESS);
    }
    let parts = args
        .shards
        .iter()
        .map(|d| Ok((parse::<RegressReport>(d)?, d.display().to_string())))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let whole = RegressReport::merge(&parts)?;
    let status = whole.print();
    create_dir(&args.out)?;
    crate::fsutil::write_atomic(
        &args.out.join("report.json"),
        serde_json::to_string_pretty(&whole)?.as_bytes(),
    )?;
    println!("wrote {}", args.out.join("report.json").display());
    Ok(status)
}

fn read_report(dir: &Path) -> anyhow::Result<serde_json::Value> {
    let path = dir.join("report.json");
    if !path.exists() {
        anyhow::bail!(
            "{}: neither a dataset (dataset.json) nor a report (report.json)",
            dir.display()
        );
    }
    let text =
        std::fs::read_to_string(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

fn parse<T: serde::de::DeserializeOwned>(dir: &Path) -> anyhow::Result<T> {
    let path = dir.join("report.json");
    serde_json::from_value(read_report(dir)?).map_err(|e| {
        anyhow::anyhow!(
            "{}: not a report of the same kind as the others: {e}",
            path.display()
        )
    })
}

/// The shards' progress plots and episode animations, named by episode number, side by
/// side in the merged report's folder.
fn copy_plots(shards: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    for sub in ["plots", "videos"] {
        for shard in shards {
            let Ok(entries) = std::fs::read_dir(shard.join(sub)) else {
                continue;
            };
            create_dir(&out.join(sub))?;
            for e in entries.flatten() {
                let to = out.join(sub).join(e.file_name());
                std::fs::copy(e.path(), &to).map_err(|err| {
                    anyhow::anyhow!("copying {} to {}: {err}", e.path().display(), to.display())
                })?;
            }
        }
    }
    Ok(())
}
