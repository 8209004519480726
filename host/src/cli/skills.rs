//! `must skills`: what plugins were found, and which files failed.

use std::process::ExitCode;

use serde::Serialize;

use super::PluginArgs;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub plugins: PluginArgs,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Entry {
    name: String,
    version: String,
    api_version: String,
    file: String,
    segments: Vec<String>,
    threshold: f32,
    summary: String,
}

#[derive(Serialize)]
struct Listing {
    skills: Vec<Entry>,
    errors: Vec<ErrorEntry>,
}

#[derive(Serialize)]
struct ErrorEntry {
    file: String,
    error: String,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let reg = args.plugins.discover()?;
    let listing = Listing {
        skills: reg
            .plugins
            .iter()
            .map(|p| Entry {
                name: p.name().to_string(),
                version: p.version().to_string(),
                api_version: p.api_version.to_string(),
                file: p.path.display().to_string(),
                segments: p.segments(),
                threshold: p.descriptor.threshold,
                summary: p.descriptor.summary.to_string(),
            })
            .collect(),
        errors: reg
            .errors
            .iter()
            .map(|e| ErrorEntry {
                file: e.path.display().to_string(),
                error: e.reason.clone(),
            })
            .collect(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&listing)?);
    } else {
        println!(
            "{:<8} {:<8} {:<5} {:<24} {:<6} file",
            "skill", "version", "api", "segments", "θ"
        );
        for s in &listing.skills {
            println!(
                "{:<8} {:<8} {:<5} {:<24} {:<6} {}",
                s.name,
                s.version,
                s.api_version,
                s.segments.join(","),
                s.threshold,
                s.file
            );
        }
    }
    for e in &reg.errors {
        eprintln!("error: {e}");
    }
    Ok(if reg.errors.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    })
}
