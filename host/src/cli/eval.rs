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
    /// Progress plots to draw (for the first episodes), per MuST model.
    #[arg(long, default_value_t = 4)]
    pub plots: usize,
    /// Episodes to animate for report.html (the first ones), per model: both camera views
    /// at every inference with the step, the chosen skill and each ρ drawn on.
    #[arg(long, default_value_t = 2)]
    pub videos: usize,
    /// Run only part I of N (from 0) of the episodes; `must merge` joins the parts' reports
    /// into the whole run's.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::shard::Shard>,
    #[command(flatten)]
    pub camera: super::CameraArgs,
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
pub fn print_summary(report: &Report) {
    println!("{}", report.policy);
    print!("{}", report.table());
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
    let shard = args.shard.unwrap_or(crate::shard::Shard::WHOLE);
    let camera = args.camera.camera_noise;
    let planned = plan(&task, &objects, args.episodes_per_goal, args.seed);
    // A shard numbers its episodes as the whole run does (plots are named by that number).
    let first_index = shard.range(planned.len()).start;
    let episodes = &planned[shard.range(planned.len())];
    let names = segment_names(&sequence);
    let report = match args.policy {
        Policy::Expert => {
            let bar = progress_bar(episodes.len() as u64, "eval");
            let outcomes = run_experts(&sequence, &task, episodes, camera, || bar.inc(1));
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
            for (m, dir) in args.models.iter().enumerate() {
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
                let videos = args.videos.saturating_sub(first_index);
                let (outcomes, logs, drawn) = crate::eval::model::run(
                    &sequence,
                    &policy,
                    &task,
                    episodes,
                    camera,
                    videos,
                    || bar.inc(1),
                );
                bar.finish_and_clear();
                // Files are named by the episode's number in the whole run, and by the
                // model's place on the command line when two models are of one kind.
                let kind = match m {
                    0 => model.kind.name().to_string(),
                    m => format!("{}-{m}", model.kind.name()),
                };
                let mut figures = Vec::new();
                if !drawn.is_empty() {
                    create_dir(&args.out.join("videos"))?;
                }
                for (i, video) in &drawn {
                    let o = &outcomes[*i];
                    let file =
                        format!("videos/{kind}-{:02}-{}.gif", first_index + i, o.goal.name());
                    let frames = video.write(&args.out.join(&file), 100)?;
                    figures.push(crate::eval::Figure {
                        file,
                        episode: first_index + i,
                        seed: o.seed,
                        frames: Some(frames),
                    });
                }
                if model.kind == backbone::PolicyKind::Must {
                    let plots = args.out.join("plots");
                    create_dir(&plots)?;
                    let skills: Vec<String> =
                        sequence.iter().map(|p| p.name().to_string()).collect();
                    let plotted = args.plots.saturating_sub(first_index);
                    for (i, (o, log)) in outcomes.iter().zip(&logs).take(plotted).enumerate() {
                        let i = first_index + i;
                        let name = format!("{kind}-{i:02}-{}.png", o.goal.name());
                        let verdict = if o.completed { "completed" } else { "failed" };
                        let title = format!(
                            "episode {i}, goal {}, {verdict} in {} steps",
                            o.goal.name(),
                            o.total_steps
                        );
                        progress_plot(log, &skills, o.total_steps, &title, &plots.join(&name))?;
                        figures.push(crate::eval::Figure {
                            file: format!("plots/{name}"),
                            episode: i,
                            seed: o.seed,
                            frames: None,
                        });
                    }
                }
                let mut report = Report::with_inferences(
                    &label, &task.name, args.seed, &outcomes, &logs, &names,
                );
                report.closed_loop = Some(closed_loop(&policy, &sequence));
                report.device = Some(super::device_name(device));
                figures.sort_by_key(|f| (f.episode, f.frames.is_none()));
                report.figures = figures;
                reports.push(report);
            }
            let mut main = reports.remove(0);
            main.comparisons = reports.iter().map(|b| Comparison::new(&main, b)).collect();
            main.baselines = reports;
            main
        }
    };
    let mut report = report;
    report.shard = (!shard.is_whole()).then_some(shard);
    report.set_camera_noise(camera);
    write_report(&report, &args.out)?;
    Ok(ExitCode::SUCCESS)
}

/// Print a report's tables and write its files into `out`.
pub fn write_report(report: &Report, out: &std::path::Path) -> anyhow::Result<()> {
    print_summary(report);
    for (b, c) in report.baselines.iter().zip(&report.comparisons) {
        println!();
        print_summary(b);
        match (
            c.mean_execution_steps,
            c.baseline_mean_execution_steps,
            c.speedup,
        ) {
            (Some(a), Some(bm), Some(s)) => println!(
                "on the {} episodes both completed: {a:.0} vs {bm:.0} execution steps ({})",
                c.both_completed,
                Comparison::speed_words(s)
            ),
            _ => println!("no episode was completed by both"),
        }
    }
    let json = serde_json::to_string_pretty(report)?;
    write_atomic(&out.join("report.json"), json.as_bytes())?;
    write_atomic(&out.join("report.md"), report.markdown().as_bytes())?;
    write_atomic(
        &out.join("report.html"),
        crate::eval::html(report).as_bytes(),
    )?;
    println!("wrote {}", out.join("report.json").display());
    Ok(())
}
