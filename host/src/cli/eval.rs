//! `must eval`: closed-loop episodes, the paper's table, `report.json` and `report.md`.

use std::path::PathBuf;
use std::process::ExitCode;

use super::PluginArgs;
use crate::cell::Catalogue;
use crate::episode::{DisturbKind, Disturbances, run_expert};
use crate::eval::log::{EpisodeLog, Logged, read_log};
use crate::eval::model::{LoopOverrides, LoopSettings, bind, closed_loop};
use crate::eval::{
    Comparison, EpisodeEntry, Report, fault_status, plan, progress_bar, segment_names, write_report,
};
use crate::fsutil::create_dir;
use crate::task::{GoalMode, Task, resolve_objects};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// The plugins' scripted experts, skills switched by their success tests.
    Expert,
    /// A trained model (`--model`): MuST with ProGSS, or a single-head baseline.
    Model,
    /// A model behind `must serve` (`--server`): the cell runs here, every inference there.
    Remote,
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
    #[arg(long, value_parser = super::numbers::episodes_per_goal, default_value_t = 10)]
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
    /// The policy server for `--policy remote`: HOST:PORT or unix:PATH.
    #[arg(long, value_name = "ADDR")]
    pub server: Option<crate::serve::Address>,
    /// Control steps between inferences (each runs that many actions of the chunk).
    /// Default: the model's own `[closed_loop]` setting (10 for the shipped models).
    #[arg(long, value_parser = super::numbers::iterations::<usize>)]
    pub infer_every: Option<usize>,
    /// Temporal ensembling: run the weighted mean of every overlapping chunk's action, an
    /// older prediction weighted by exp(-DECAY · its age in steps). Default: the model's own
    /// setting (off for the shipped models). Measured no gain (docs/experiments.md).
    #[arg(
        value_parser = super::numbers::rate_f32,
        long,
        value_name = "DECAY",
        help_heading = "Experimental (measured no gain)"
    )]
    pub ensemble: Option<f32>,
    /// ProGSS hysteresis: a skill before the one running is taken up again only when its
    /// progress falls below θ minus this (0: the paper's rule, back as soon as ρ < θ).
    /// Default: the model's own setting (0 for the shipped models).
    #[arg(long, value_parser = super::numbers::fraction_f32, value_name = "MARGIN")]
    pub hysteresis: Option<f32>,
    /// ProGSS termination threshold θ for a skill, replacing its plugin's own for this run
    /// (e.g. `flip=0.99`); may be given several times.
    #[arg(long = "threshold", value_name = "SKILL=θ", value_parser = parse_threshold)]
    pub thresholds: Vec<(String, f32)>,
    /// ProGSS hysteresis of one skill (e.g. `center=0.4`), replacing the model's own for it;
    /// may be given several times.
    #[arg(long = "skill-hysteresis", value_name = "SKILL=MARGIN", value_parser = parse_threshold)]
    pub skill_hysteresis: Vec<(String, f32)>,
    /// How the models are told the goal: the instruction, or the goal image (the empty
    /// packing tote with the goal corner marked; a model trained with goal images only).
    #[arg(long, value_enum, default_value_t = GoalMode::Language)]
    pub goal_mode: GoalMode,
    /// Progress plots to draw (for the first episodes), per MuST model.
    #[arg(long, value_parser = super::numbers::items, default_value_t = 4)]
    pub plots: usize,
    /// Episodes to animate for report.html (the first ones), per model: both camera views
    /// at every inference with the step, the chosen skill and each ρ drawn on.
    #[arg(long, value_parser = super::numbers::items, default_value_t = 2)]
    pub videos: usize,
    /// Run only part I of N (from 0) of the episodes; `must merge` joins the parts' reports
    /// into the whole run's.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::shard::Shard>,
    #[command(flatten)]
    pub camera: super::CameraArgs,
    /// Disturb episodes, the world changes ProGSS should recover from (comma-separated):
    /// `knock-back` (after flip succeeded, the object leans on the wall again),
    /// `pre-flipped` (it starts lying pickable), `drop` (the cup lets go mid-carry over the
    /// picking tote), `nudge` (the packed object is shoved out of its corner). Each episode
    /// draws at most one, and its moment, from its own seed.
    #[arg(long, value_enum, value_delimiter = ',', value_name = "KINDS")]
    pub disturb: Vec<DisturbKind>,
    /// Chance that an episode is disturbed (by one of `--disturb`'s kinds, drawn uniformly).
    #[arg(long, value_parser = super::numbers::fraction_f32, default_value_t = 1.0, value_name = "RATE")]
    pub disturb_rate: f32,
    /// Output folder for report.json and report.md.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Continue a run that was stopped: keep the episodes its `episodes/` log holds, run
    /// the rest, and write the report the uninterrupted run would have written.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub batch: super::BatchArgs,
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

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let catalogue = Catalogue::builtin();
    let task = Task::load(&args.task, &catalogue)?;
    let objects = resolve_objects(&args.objects, &task, &catalogue)?;
    let (reg, sequence) = args.plugins.load_for_task(&task)?;
    let sequence: Vec<&_> = sequence.iter().collect();
    if args.policy == Policy::Expert {
        // The experts run no model: a model flag would be silently ignored.
        let model_flags = [
            (!args.models.is_empty(), "--model"),
            (args.server.is_some(), "--server"),
            (args.infer_every.is_some(), "--infer-every"),
            (args.ensemble.is_some(), "--ensemble"),
            (args.hysteresis.is_some(), "--hysteresis"),
            (!args.thresholds.is_empty(), "--threshold"),
            (!args.skill_hysteresis.is_empty(), "--skill-hysteresis"),
            (args.goal_mode != GoalMode::Language, "--goal-mode"),
        ];
        if let Some((_, flag)) = model_flags.iter().find(|(given, _)| *given) {
            anyhow::bail!(
                "{flag} is for --policy model or remote; --policy expert runs the plugins' experts"
            );
        }
    }
    let disturbances =
        Disturbances::of_flags(&args.disturb, args.disturb_rate, &sequence, &task.path)?;
    if args.policy == Policy::Model {
        // Where the model runs, checked before anything is written.
        args.batch.inference.resolve(args.device.resolve()?)?;
    }
    crate::eval::log::refuse_earlier_run(&args.out, args.resume)?;
    create_dir(&args.out)?;

    let shard = args.shard.unwrap_or(crate::shard::Shard::WHOLE);
    let camera = args.camera.camera_noise;
    let mut planned = plan(&task, &objects, args.episodes_per_goal, args.seed);
    for e in &mut planned {
        e.disturbance = disturbances.draw(e.seed);
    }
    // A shard numbers its episodes as the whole run does (plots are named by that number).
    let first_index = shard.range(planned.len()).start;
    let episodes = &planned[shard.range(planned.len())];
    let names = segment_names(&sequence);
    let object_names: Vec<&str> = objects.iter().map(|o| o.name()).collect();
    // What makes this run this run, for `--resume` (`videos` and `plots` only draw it).
    let run_of = |policy: serde_json::Value| {
        let mut run = serde_json::json!({
            "command": "eval",
            "task": task.name,
            "task_file": std::fs::read_to_string(&task.path).unwrap_or_default(),
            "seed": args.seed,
            "episodes_per_goal": args.episodes_per_goal,
            "objects": object_names,
            "shard": shard.to_string(),
            "camera_noise": camera.to_string(),
            "policy": policy,
        });
        // Only when given, so that a run from before `--disturb` resumes.
        if !disturbances.is_none() {
            run["disturb"] =
                serde_json::json!(args.disturb.iter().map(|k| k.name()).collect::<Vec<_>>());
            run["disturb_rate"] = serde_json::json!(args.disturb_rate);
        }
        run
    };
    let (mut report, mut plugin_faults) = match args.policy {
        Policy::Expert => (
            experts(
                &args,
                &task,
                &sequence,
                &names,
                episodes,
                first_index,
                &run_of,
            )?,
            0,
        ),
        Policy::Model | Policy::Remote => {
            let run = super::eval_subject::Run {
                args: &args,
                task: &task,
                sequence: &sequence,
                names: &names,
                episodes: episodes.len(),
                first_index,
                run_of: &run_of,
            };
            let evaluated = match args.policy {
                Policy::Remote => vec![super::eval_remote::evaluate(&run, &planned)?],
                _ => models(&run, &reg.plugins, &planned)?,
            };
            joined(evaluated)?
        }
    };
    plugin_faults += report.plugin_faults;
    report.shard = (!shard.is_whole()).then_some(shard);
    report.set_camera_noise(camera);
    write_report(&report, &args.out)?;
    Ok(fault_status(plugin_faults))
}

/// The plugins' experts over this shard's `episodes` (the run's first is `first_index`),
/// each logged as it finishes.
fn experts(
    args: &Args,
    task: &Task,
    sequence: &[&crate::plugins::Plugin],
    names: &crate::eval::SegmentNames,
    episodes: &[crate::eval::PlannedEpisode],
    first_index: usize,
    run_of: &dyn Fn(serde_json::Value) -> serde_json::Value,
) -> anyhow::Result<Report> {
    let camera = args.camera.camera_noise;
    let log_path = args.out.join("episodes/expert.jsonl");
    let log = EpisodeLog::open(&log_path, run_of(serde_json::json!("expert")), args.resume)?;
    stop_on_hang(&args.out, &log_path, "expert", &task.name, args.seed, names);
    let pending: Vec<usize> = (0..episodes.len())
        .filter(|i| !log.done().contains_key(&(first_index + i)))
        .collect();
    let bar = progress_bar(pending.len() as u64, "eval");
    let cores = crate::parallel::cores();
    crate::plugins::prestart(sequence, pending.len(), cores);
    let logged = crate::parallel::map(
        &pending,
        cores,
        |&i| {
            let o = run_expert(sequence, &episodes[i].spec(task, camera), None);
            let l = Logged {
                index: first_index + i,
                entry: EpisodeEntry::of(&o, Vec::new(), names),
                frames: None,
            };
            let written = log.append(&l);
            (l, written)
        },
        || bar.inc(1),
    );
    bar.finish_and_clear();
    let entries = finished(&log, logged)?;
    Ok(Report::from_entries(
        "expert", &task.name, args.seed, entries, names,
    ))
}

/// The evaluated policies as one report: the first's, the others its baselines (each
/// compared with it), their animations drawn and logged; and the episodes lost to plugin
/// faults in the baselines.
fn joined(evaluated: Vec<super::eval_subject::Evaluated>) -> anyhow::Result<(Report, usize)> {
    let mut reports = Vec::new();
    let mut logs = Vec::new();
    let mut unwritten = Vec::new();
    for (m, e) in evaluated.into_iter().enumerate() {
        reports.push(e.report);
        logs.push(e.log);
        unwritten.extend(e.unwritten.into_iter().map(|(l, w)| (m, l, w)));
    }
    for (m, mut l, writer) in unwritten {
        let written = writer
            .join()
            .unwrap_or_else(|_| Err(anyhow::anyhow!("drawing it panicked")));
        // An animation that could not be drawn costs the animation, never the episode.
        if let Err(e) = written {
            eprintln!("warning: episode {}'s animation: {e:#}", l.index);
            l.frames = None;
            reports[m]
                .figures
                .retain(|f| f.episode != l.index || f.frames.is_none());
        }
        logs[m].append(&l)?;
    }
    let mut main = reports.remove(0);
    let faults = reports.iter().map(|r| r.plugin_faults).sum::<usize>();
    main.comparisons = reports.iter().map(|b| Comparison::new(&main, b)).collect();
    main.baselines = reports;
    Ok((main, faults))
}

/// Each `--model` over the run's episodes, in this process: the first is reported, the
/// others are its baselines.
fn models(
    run: &super::eval_subject::Run,
    plugins: &[crate::plugins::Plugin],
    planned: &[crate::eval::PlannedEpisode],
) -> anyhow::Result<Vec<super::eval_subject::Evaluated>> {
    let args = run.args;
    if args.models.is_empty() {
        anyhow::bail!("--policy model needs --model DIR");
    }
    // The children of isolated plugins start while the model loads.
    let in_flight = crate::eval::episodes_in_flight(args.batch.size);
    crate::plugins::prestart(run.sequence, run.episodes * args.models.len(), in_flight);
    crate::device::init_threads();
    let device = args.device.resolve()?;
    let engine = args.batch.inference.resolve(device)?;
    let mut evaluated = Vec::new();
    for (m, dir) in args.models.iter().enumerate() {
        let model = crate::episode::LoadedModel::load(dir, device, engine)?;
        let file = &model.file;
        let policy = bind(
            &model,
            dir,
            run.sequence,
            plugins,
            LoopSettings::resolve(file, &loop_overrides(args)),
        )?
        .with_goal_mode(args.goal_mode, dir)?;
        let lp = closed_loop(&policy, run.sequence);
        let subject = super::eval_subject::Subject {
            label: format!("{} ({})", model.kind.name(), dir.display()),
            kind: model.kind,
            policy: serde_json::json!({
                "batch": args.batch.size,
                "inference": engine.name(),
                "model": dir.display().to_string(),
                "model_file": serde_json::to_value(file)?,
                "closed_loop": serde_json::to_value(&lp)?,
            }),
            closed_loop: lp,
            device: device.name(),
        };
        evaluated.push(super::eval_subject::evaluate(
            run,
            m,
            subject,
            |pending, on_done| {
                crate::eval::run_model_episodes(
                    run.sequence,
                    &policy,
                    run.task,
                    planned,
                    pending,
                    args.camera.camera_noise,
                    args.videos,
                    args.batch.size,
                    on_done,
                )
            },
        )?);
    }
    Ok(evaluated)
}

/// The closed-loop flags of `args`.
pub(super) fn loop_overrides(args: &Args) -> LoopOverrides {
    LoopOverrides {
        infer_every: args.infer_every,
        ensemble: args.ensemble,
        hysteresis: args.hysteresis,
        thresholds: args.thresholds.clone(),
        skill_hysteresis: args.skill_hysteresis.clone(),
    }
}

/// The log's earlier episodes and this run's, in episode order; an episode whose line could
/// not be written fails the run (its result would be lost to `--resume`).
fn finished(
    log: &EpisodeLog,
    new: Vec<(Logged, anyhow::Result<()>)>,
) -> anyhow::Result<Vec<EpisodeEntry>> {
    let mut all: std::collections::BTreeMap<usize, EpisodeEntry> = log
        .done()
        .iter()
        .map(|(i, l)| (*i, l.entry.clone()))
        .collect();
    for (l, written) in new {
        written?;
        all.insert(l.index, l.entry);
    }
    Ok(all.into_values().collect())
}

/// Should an in-process plugin call hang while `policy` runs, write the report of its
/// episodes finished so far (from its log, which the hung thread does not hold) first.
pub(super) fn stop_on_hang(
    out: &std::path::Path,
    log: &std::path::Path,
    policy: &str,
    task: &str,
    seed: u64,
    names: &crate::eval::SegmentNames,
) {
    let (out, log, policy, task, names) = (
        out.to_path_buf(),
        log.to_path_buf(),
        policy.to_string(),
        task.to_string(),
        names.clone(),
    );
    crate::plugins::watchdog::on_hang(move |why| {
        let Ok(done) = read_log(&log) else { return };
        let entries = done.into_iter().map(|l| l.entry).collect();
        let mut report = Report::from_entries(&policy, &task, seed, entries, &names);
        report.stopped = Some(why.to_string());
        if write_report(&report, &out).is_ok() {
            eprintln!(
                "wrote the report of the {} episodes finished; --resume continues the run",
                report.episodes
            );
        }
    });
}
