//! `must compare`: pool `eval` reports (seed sets, training draws) into one table with
//! every rate's Wilson interval and the Fisher exact test between the recipes.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::eval::Report;
use crate::fsutil::write_atomic;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// `must eval` output folders (or their report.json files). Models are pooled by their
    /// label, e.g. `must (models/default)`; recipes by the label's first word.
    #[arg(value_name = "REPORT", required = true)]
    pub reports: Vec<PathBuf>,
    /// Also write the tables (`.md`) or the numbers (`.json`) to this file.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let reports = args
        .reports
        .iter()
        .map(|p| {
            let file = if p.is_dir() {
                p.join("report.json")
            } else {
                p.clone()
            };
            let text = std::fs::read_to_string(&file)
                .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
            serde_json::from_str::<Report>(&text)
                .map_err(|e| anyhow::anyhow!("{}: not a `must eval` report: {e}", file.display()))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let c = crate::eval::compare(&reports);
    let md = c.markdown();
    print!("{md}");
    if let Some(out) = &args.out {
        let body = match out.extension().and_then(|e| e.to_str()) {
            Some("json") => serde_json::to_string_pretty(&c)?,
            _ => md,
        };
        write_atomic(out, body.as_bytes())?;
        println!("wrote {}", out.display());
    }
    Ok(ExitCode::SUCCESS)
}
