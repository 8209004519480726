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
    /// A model folder: mark each skill trained (the model has its head) or untrained.
    #[arg(long, value_name = "DIR")]
    pub model: Option<std::path::PathBuf>,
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
    /// Where its code runs: `in-process`, or `isolated` (a child process per instance).
    runs: &'static str,
    /// With `--model`: whether the model has a head for this skill.
    #[serde(skip_serializing_if = "Option::is_none")]
    trained: Option<bool>,
    /// With `--model`: how its head was made (trained, expanded, finetuned), or `untrained`.
    #[serde(skip_serializing_if = "Option::is_none")]
    head: Option<String>,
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
    let model = args
        .model
        .as_ref()
        .map(|d| engine::read_model_file(d))
        .transpose()?;
    let trained = |name: &str| {
        model
            .as_ref()
            .map(|m| m.policy == "single-head" || m.heads.contains_key(name))
    };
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
                runs: if p.isolated() {
                    "isolated"
                } else {
                    "in-process"
                },
                trained: trained(p.name()),
                head: model.as_ref().map(|m| {
                    if m.policy == "single-head" {
                        "single head".to_string()
                    } else {
                        m.head_origin(p.name())
                            .map_or("untrained".to_string(), |o| o.made.name().to_string())
                    }
                }),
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
    let mut errors: Vec<String> = reg.errors.iter().map(|e| e.to_string()).collect();
    if let (Some(m), Some(dir)) = (&model, &args.model)
        && m.policy == "must"
    {
        for head in m.heads.keys().filter(|h| reg.get(h).is_none()) {
            errors.push(format!(
                "{}: the model has a head for skill `{head}`, but no plugin provides it",
                dir.display()
            ));
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&listing)?);
    } else {
        let with_model = model.is_some();
        println!(
            "{:<8} {:<8} {:<5} {:<24} {:<6} {:<10} {}file",
            "skill",
            "version",
            "api",
            "segments",
            "θ",
            "runs",
            if with_model { "head       " } else { "" }
        );
        for s in &listing.skills {
            println!(
                "{:<8} {:<8} {:<5} {:<24} {:<6} {:<10} {}{}",
                s.name,
                s.version,
                s.api_version,
                s.segments.join(","),
                s.threshold,
                s.runs,
                s.head
                    .as_ref()
                    .map(|h| format!("{h:<11}"))
                    .unwrap_or_default(),
                s.file
            );
        }
    }
    // Every problem is printed; a model with a head no plugin provides cannot be run.
    for e in &errors {
        eprintln!("error: {e}");
    }
    Ok(if errors.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(crate::exit::USAGE)
    })
}
