//! `must eval`: closed-loop episodes, the paper's table, `report.json` and `report.md`.

use std::path::PathBuf;
use std::process::ExitCode;

use indicatif::{ProgressBar, ProgressStyle};

use super::PluginArgs;
use crate::cell::{Catalogue, ObjectKind};
use crate::eval::model::{LoopOverrides, LoopSettings, bind, closed_loop, progress_plot};
use crate::eval::{Comparison, Report, plan, run_experts, segment_names};
use crate::fsutil::{create_dir, write_atomic};
use crate::task::Task;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// The plugins' scripted experts, skills switched by their success tests.
    Expert,
    /// A trained model (`--model`): MuST with ProGSS, or a single-head baseline.
    Model,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task file (TOML), e.g. tasks/pick-n-pack.toml.
    #[arg(long, value_name = "FILE")]
    pub task: PathBuf,
    /// Who acts.
    #[arg(long, value_enum, default_value_t = Policy::Expert)]
    pub policy: Policy,
    /// Episodes for each goal corner (and each object).
    #[arg(long, default_value_t = 10)]
    pub episodes_per_goal: u64,
    /// Seed of the run; each episode's seed is derived from it.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Comma-separated object names (default: the task's objects).
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub objects: Vec<String>,
    /// Model folder(s) for `--policy model`. With several, the first is reported and the
    /// others are evaluated on the same episodes as its baselines.
    #[arg(long = "model", value_name = "DIR")]
    pub models: Vec<PathBuf>,
    /// Control steps between inferences (each runs that many actions of the chunk).
    /// Default: the model's own `[closed_loop]` setting (10 for the shipped models).
    #[arg(long)]
    pub infer_every: Option<usize>,
    /// Temporal ensembling: run the weighted mean of every overlapping chunk's action, an
    /// older prediction weighted by exp(-DECAY · its age in steps). Default: the model's own
    /// setting (off for the shipped models). Measured no gain (docs/experiments.md).
    #[arg(
        long,
        value_name = "DECAY",
        help_heading = "Experimental (measured no gain)"
    )]
    pub ensemble: Option<f32>,
    /// ProGSS hysteresis: a skill before the one running is taken up again only when its
    /// progress falls below θ minus this (0: the paper's rule, back as soon as ρ < θ).
    /// Default: the model's own setting (0 for the shipped models).
    #[arg(long, value_name = "MARGIN")]
    pub hysteresis: Option<f32>,
    /// ProGSS termination threshold θ for a skill, replacing its plugin's own for this run
    /// (e.g. `flip=0.99`); may be given several times.
    #[arg(long = "threshold", value_name = "SKILL=θ", value_parser = parse_threshold)]
    pub thresholds: Vec<(String, f32)>,
    /// ProGSS hysteresis of one skill (e.g. `center=0.4`), replacing the model's own for it;
    /// may be given several times.
    #[arg(long = "skill-hysteresis", value_name = "SKILL=MARGIN", value_parser = parse_threshold)]
    pub skill_hysteresis: Vec<(String, f32)>,
    /// Progress plots to draw (for the first episodes), per model.
    #[arg(long, default_value_t = 4)]
    pub plots: usize,
    /// Output folder for report.json and report.md.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

/// `SKILL=θ` of `--threshold`.
fn parse_threshold(s: &str) -> Result<(String, f32), String> {
    let (skill, theta) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected SKILL=θ, e.g. flip=0.99"))?;
    let theta: f32 = theta
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: θ `{theta}` is not a number"))?;
    Ok((skill.trim().to_string(), theta))
}

/// Objects named on the command line, or the task's own.
pub fn resolve_objects(
    names: &[String],
    task: &Task,
    catalogue: &Catalogue,
) -> anyhow::Result<Vec<ObjectKind>> {
    let names = if names.is_empty() {
        &task.objects
    } else {
        names
    };
    if names.is_empty() {
        anyhow::bail!(
            "no objects: give --objects or list `objects` in {}",
            task.path.display()
        );
    }
    names
        .iter()
        .map(|n| {
            catalogue
                .get(n)
                .cloned()
                .map_err(|e| anyhow::anyhow!("--objects: {e}"))
        })
        .collect()
}

pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// A report's policy, its table and its task completion, for the terminal.
fn print_summary(report: &Report, names: &crate::eval::SegmentNames) {
    println!("{}", report.policy);
    print!("{}", report.table(names));
    println!(
        "task completion {:.1}% over {} episodes",
        report.task_completion * 100.0,
        report.episodes
    );
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let catalogue = Catalogue::builtin();
    let task = Task::load(&args.task, &catalogue)?;
    let objects = resolve_objects(&args.objects, &task, &catalogue)?;
    let (reg, sequence) = args.plugins.load_for_task(&task)?;
    let sequence: Vec<&_> = sequence.iter().collect();
    create_dir(&args.out)?;

    if args.policy == Policy::Expert {
        // The experts run no model: a model flag would be silently ignored.
        let model_flags = [
            (!args.models.is_empty(), "--model"),
            (args.infer_every.is_some(), "--infer-every"),
            (args.ensemble.is_some(), "--ensemble"),
            (args.hysteresis.is_some(), "--hysteresis"),
            (!args.thresholds.is_empty(), "--threshold"),
            (!args.skill_hysteresis.is_empty(), "--skill-hysteresis"),
        ];
        if let Some((_, flag)) = model_flags.iter().find(|(given, _)| *given) {
            anyhow::bail!(
                "{flag} is for --policy model; --policy expert runs the plugins' experts"
            );
        }
    }
    let episodes = plan(&task, &objects, args.episodes_per_goal, args.seed);
    let names = segment_names(&sequence);
    let report = match args.policy {
        Policy::Expert => {
            let bar = progress_bar(episodes.len() as u64, "eval");
            let outcomes = run_experts(&sequence, &task, &episodes, || bar.inc(1));
            bar.finish_and_clear();
            Report::new("expert", &task.name, args.seed, &outcomes, &names)
        }
        Policy::Model => {
            if args.models.is_empty() {
                anyhow::bail!("--policy model needs --model DIR");
            }
            backbone::init_threads();
            let device = args.device.resolve()?;
            let mut reports = Vec::new();
            for dir in &args.models {
                let (model, file) = backbone::load(dir, device)?;
                let policy = bind(
                    &model,
                    &file,
                    dir,
                    &sequence,
                    &reg.plugins,
                    LoopSettings::resolve(
                        &file,
                        &LoopOverrides {
                            infer_every: args.infer_every,
                            ensemble: args.ensemble,
                            hysteresis: args.hysteresis,
                            thresholds: args.thresholds.clone(),
                            skill_hysteresis: args.skill_hysteresis.clone(),
                        },
                    ),
                )?;
                let label = format!("{} ({})", model.kind.name(), dir.display());
                let bar = progress_bar(
                    episodes.len() as u64,
                    &format!("eval {}", model.kind.name()),
                );
                let (outcomes, logs) =
                    crate::eval::model::run(&sequence, &policy, &task, &episodes, || bar.inc(1));
                bar.finish_and_clear();
                if model.kind == backbone::PolicyKind::Must {
                    let plots = args.out.join("plots");
                    create_dir(&plots)?;
                    let skills: Vec<String> =
                        sequence.iter().map(|p| p.name().to_string()).collect();
                    for (i, (o, log)) in outcomes.iter().zip(&logs).take(args.plots).enumerate() {
                        let name = format!("{}-{i:02}-{}.png", model.kind.name(), o.goal.name());
                        let verdict = if o.completed { "completed" } else { "failed" };
                        let title = format!(
                            "episode {i}, goal {}, {verdict} in {} steps",
                            o.goal.name(),
                            o.total_steps
                        );
                        progress_plot(log, &skills, o.total_steps, &title, &plots.join(name))?;
                    }
                }
                let mut report = Report::with_inferences(
                    &label, &task.name, args.seed, &outcomes, &logs, &names,
                );
                report.closed_loop = Some(closed_loop(&policy, &sequence));
                report.device = Some(super::device_name(device));
                reports.push(report);
            }
            let mut main = reports.remove(0);
            main.comparisons = reports.iter().map(|b| Comparison::new(&main, b)).collect();
            main.baselines = reports;
            main
        }
    };
    print_summary(&report, &names);
    for (b, c) in report.baselines.iter().zip(&report.comparisons) {
        println!();
        print_summary(b, &names);
        match (
            c.mean_execution_steps,
            c.baseline_mean_execution_steps,
            c.speedup,
        ) {
            (Some(a), Some(bm), Some(s)) => println!(
                "on the {} episodes both completed: {a:.0} vs {bm:.0} execution steps ({:+.1}% faster)",
                c.both_completed,
                s * 100.0
            ),
            _ => println!("no episode was completed by both"),
        }
    }
    let json = serde_json::to_string_pretty(&report)?;
    write_atomic(&args.out.join("report.json"), json.as_bytes())?;
    write_atomic(
        &args.out.join("report.md"),
        report.markdown(&names).as_bytes(),
    )?;
    println!("wrote {}", args.out.join("report.json").display());
    Ok(ExitCode::SUCCESS)
}
