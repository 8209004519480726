//! `must regress`: each trained skill alone, closed loop with its own head, from its own
//! scene sampler, against the regression floor its plugin declares.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use serde::Serialize;

use super::PluginArgs;
use super::eval::progress_bar;
use crate::cell::Catalogue;
use crate::eval::PlannedEpisode;
use crate::eval::model::{LoopOverrides, LoopSettings, bind};
use crate::fsutil::{create_dir, write_atomic};
use crate::task::Task;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The trained model.
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Skills to check (default: every skill the model has a head for); repeatable.
    #[arg(long = "skill", value_name = "NAME")]
    pub skills: Vec<String>,
    /// Episodes per skill (default: the episodes its plugin's regression floor asks for).
    #[arg(long)]
    pub episodes: Option<u32>,
    /// Seed of the run; each episode's seed is derived from it.
    #[arg(long, default_value_t = 2000)]
    pub seed: u64,
    /// Folder for report.json (default: none written).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

/// One skill's verdict.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SkillVerdict {
    pub episodes: u32,
    pub successes: u32,
    pub rate: f32,
    pub floor: f32,
    pub passed: bool,
    /// Why each failed episode failed, by its seed.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub failures: Vec<String>,
}

#[derive(Debug, Serialize)]
struct RegressReport {
    model: String,
    seed: u64,
    skills: BTreeMap<String, SkillVerdict>,
}

/// The episodes of a skill's suite: goals in turn, seeds derived from the run's seed.
fn suite(task: &Task, object: &crate::cell::ObjectKind, n: u32, seed: u64) -> Vec<PlannedEpisode> {
    (0..n as u64)
        .map(|i| {
            let goal = task.goals[i as usize % task.goals.len()];
            PlannedEpisode {
                seed: crate::eval::episode_seed(
                    seed,
                    object.name(),
                    goal,
                    i / task.goals.len() as u64,
                ),
                object: object.clone(),
                goal,
            }
        })
        .collect()
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let registry = args.plugins.load_all()?;
    backbone::init_threads();
    let (model, file) = backbone::load(&args.model, args.device.resolve()?)?;
    if model.kind != backbone::PolicyKind::Must {
        anyhow::bail!(
            "{}: a {} model has no per-skill heads to regress",
            args.model.display(),
            model.kind.name()
        );
    }
    let skills: Vec<String> = if args.skills.is_empty() {
        model.heads.iter().map(|(n, _)| n.clone()).collect()
    } else {
        args.skills.clone()
    };
    if args.episodes == Some(0) {
        anyhow::bail!("--episodes must be at least 1");
    }
    let catalogue = Catalogue::builtin();
    let object = catalogue
        .get("long-box")
        .cloned()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let settings = LoopSettings::resolve(&file, &LoopOverrides::default());
    let mut verdicts = BTreeMap::new();
    for name in &skills {
        let plugin = registry
            .get(name)
            .ok_or_else(|| anyhow::anyhow!("--skill {name}: no plugin provides it"))?;
        if model.head_index(name).is_none() {
            anyhow::bail!(
                "--skill {name}: {} has no head for it (expand it first)",
                args.model.display()
            );
        }
        let floor = plugin.descriptor.regression;
        let n = args.episodes.unwrap_or(floor.episodes).max(1);
        let task = Task::solo(plugin);
        let sequence = vec![plugin];
        let policy = bind(
            &model,
            &file,
            &args.model,
            &sequence,
            &registry.plugins,
            settings.clone(),
        )?;
        let episodes = suite(&task, &object, n, args.seed);
        let bar = progress_bar(n as u64, &format!("regress {name}"));
        let (outcomes, _) =
            crate::eval::model::run(&sequence, &policy, &task, &episodes, || bar.inc(1));
        bar.finish_and_clear();
        let successes = outcomes.iter().filter(|o| o.completed).count() as u32;
        let rate = successes as f32 / n as f32;
        verdicts.insert(
            name.clone(),
            SkillVerdict {
                episodes: n,
                successes,
                rate,
                floor: floor.min_success,
                passed: rate >= floor.min_success,
                failures: outcomes
                    .iter()
                    .filter(|o| !o.completed)
                    .map(|o| {
                        format!(
                            "seed {}: {}",
                            o.seed,
                            o.failure.as_deref().unwrap_or("did not finish")
                        )
                    })
                    .collect(),
            },
        );
    }
    println!(
        "{:<10} {:>8} {:>9} {:>6} {:>6}  verdict",
        "skill", "episodes", "successes", "rate", "floor"
    );
    for (name, v) in &verdicts {
        println!(
            "{name:<10} {:>8} {:>9} {:>5.0}% {:>5.0}%  {}",
            v.episodes,
            v.successes,
            v.rate * 100.0,
            v.floor * 100.0,
            if v.passed { "pass" } else { "FAIL" }
        );
    }
    if let Some(out) = &args.out {
        create_dir(out)?;
        let report = RegressReport {
            model: args.model.display().to_string(),
            seed: args.seed,
            skills: verdicts.clone(),
        };
        write_atomic(
            &out.join("report.json"),
            serde_json::to_string_pretty(&report)?.as_bytes(),
        )?;
        println!("wrote {}", out.join("report.json").display());
    }
    Ok(if verdicts.values().all(|v| v.passed) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
