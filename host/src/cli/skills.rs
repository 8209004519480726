//! `must skills`: what plugins were found, and which files failed.

use std::process::ExitCode;

use super::PluginArgs;
use crate::plugins::listing::Listing;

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

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let reg = args.plugins.discover()?;
    let model = args
        .model
        .as_ref()
        .map(|d| engine::read_model_file(d))
        .transpose()?;
    // Given a model: whether it has each skill's head, and how that head was made.
    let listing = Listing::of(&reg, |name| {
        let m = model.as_ref()?;
        Some(if m.policy == "single-head" {
            (true, "single head".to_string())
        } else {
            let made = m.head_origin(name).map(|o| o.made.name().to_string());
            (
                m.heads.contains_key(name),
                made.unwrap_or("untrained".into()),
            )
        })
    });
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
        print!("{}", listing.table());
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
