//! One `must eval` run: a task's planned episodes acted by the plugins' experts, by models
//! in this process or by a policy server; each episode logged as it finishes (so that a
//! stopped run resumes), and all reported as one report whose first policy is compared
//! with the others.

mod in_process;
mod served;
mod subject;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::log::{EpisodeLog, Logged, read_log};
use super::{
    Comparison, EpisodeEntry, PlannedEpisode, Report, SegmentNames, plan, progress_bar,
    segment_names, write_report,
};
use crate::cell::{CameraNoise, ObjectKind};
use crate::device::Device;
use crate::episode::{DisturbKind, Disturbances, Engine, LoopOverrides, run_expert};
use crate::fsutil::create_dir;
use crate::plugins::Plugin;
use crate::serve::Address;
use crate::shard::Shard;
use crate::task::{GoalMode, Task};

/// Who acts in a run.
pub enum Acting {
    /// The plugins' scripted experts, skills switched by their success tests.
    Experts,
    /// Trained models in this process (MuST with ProGSS, or single heads): the first is
    /// reported, the others are its baselines on the same episodes.
    Models(Models),
    /// A model behind `must serve`: the cell runs here, every inference there.
    Remote(Address),
}

/// The models of a run in this process, and where they run.
pub struct Models {
    pub dirs: Vec<PathBuf>,
    pub device: Device,
    /// The engine, resolved for `device`.
    pub engine: Engine,
    /// Episodes whose inferences are batched into one forward pass.
    pub batch: usize,
}

/// What one `eval` run does, and where it writes.
pub struct Request {
    pub task: Task,
    /// The objects, each over every goal of the task.
    pub objects: Vec<ObjectKind>,
    pub acting: Acting,
    pub episodes_per_goal: u64,
    pub seed: u64,
    /// The closed-loop settings given, over each model's own.
    pub overrides: LoopOverrides,
    pub goal_mode: GoalMode,
    /// Progress plots to draw (the first episodes), per MuST model.
    pub plots: usize,
    /// Episodes to animate (the first ones), per model.
    pub videos: usize,
    pub shard: Shard,
    pub camera: CameraNoise,
    /// The disturbances to draw from, and the chance an episode gets one.
    pub disturb: Vec<DisturbKind>,
    pub disturb_rate: f32,
    /// Folder for the reports, the episode logs, the plots and the animations.
    pub out: PathBuf,
    /// Continue the run the folder's episode logs hold.
    pub resume: bool,
}

/// A finished run: its report (written to the request's `out`), and the episodes lost to
/// plugin faults, the baselines' included.
pub struct Finished {
    pub report: Report,
    pub plugin_faults: usize,
}

/// What every policy of a run shares.
#[derive(Clone, Copy)]
struct Run<'a> {
    request: &'a Request,
    sequence: &'a [&'a Plugin],
    names: &'a SegmentNames,
    /// Every episode of the run, and the number of this shard's first and how many it has.
    planned: &'a [PlannedEpisode],
    first_index: usize,
    episodes: usize,
    /// The run record of a policy's log: what makes this run this run, for `--resume`.
    run_of: &'a dyn Fn(serde_json::Value) -> serde_json::Value,
}

/// Run `request` with the task's `sequence` of plugins (among `plugins`, every one
/// loaded), and write its report.
pub fn run(
    request: &Request,
    plugins: &[Plugin],
    sequence: &[&Plugin],
) -> anyhow::Result<Finished> {
    let r = request;
    let disturbances = Disturbances::of_flags(&r.disturb, r.disturb_rate, sequence, &r.task)?;
    if matches!(&r.acting, Acting::Models(m) if m.dirs.is_empty()) {
        anyhow::bail!("--policy model needs --model DIR");
    }
    super::log::refuse_earlier_run(&r.out, r.resume)?;
    create_dir(&r.out)?;

    let mut planned = plan(&r.task, &r.objects, r.episodes_per_goal, r.seed);
    for e in &mut planned {
        e.disturbance = disturbances.draw(e.seed);
    }
    // A shard numbers its episodes as the whole run does (plots are named by that number).
    let range = r.shard.range(planned.len());
    let names = segment_names(sequence);
    // What the task file says, read once for every policy's log.
    let task_file = std::fs::read_to_string(&r.task.path).unwrap_or_default();
    let run_of = |policy| run_record(r, &task_file, &disturbances, policy);
    let run = Run {
        request: r,
        sequence,
        names: &names,
        planned: &planned,
        first_index: range.start,
        episodes: range.len(),
        run_of: &run_of,
    };
    let (mut report, mut plugin_faults) = match &r.acting {
        Acting::Experts => (experts(&run)?, 0),
        Acting::Models(models) => joined(in_process::evaluate(&run, plugins, models)?)?,
        Acting::Remote(address) => joined(vec![served::evaluate(&run, address)?])?,
    };
    plugin_faults += report.plugin_faults;
    report.shard = (!r.shard.is_whole()).then_some(r.shard);
    report.set_camera_noise(r.camera);
    write_report(&report, &r.out)?;
    Ok(Finished {
        report,
        plugin_faults,
    })
}

/// What makes run `r` this run (`videos` and `plots` only draw it), its task file's text
/// `task_file` included, with `policy`: a log resumes only a run of the same record.
fn run_record(
    r: &Request,
    task_file: &str,
    disturbances: &Disturbances,
    policy: serde_json::Value,
) -> serde_json::Value {
    let objects: Vec<&str> = r.objects.iter().map(|o| o.name()).collect();
    let mut run = serde_json::json!({
        "command": "eval",
        "task": r.task.name,
        "task_file": task_file,
        "seed": r.seed,
        "episodes_per_goal": r.episodes_per_goal,
        "objects": objects,
        "shard": r.shard.to_string(),
        "camera_noise": r.camera.to_string(),
        "policy": policy,
    });
    // Only when given, so that a run from before `--disturb` resumes.
    if !disturbances.is_none() {
        run["disturb"] = serde_json::json!(r.disturb.iter().map(|k| k.name()).collect::<Vec<_>>());
        run["disturb_rate"] = serde_json::json!(r.disturb_rate);
    }
    run
}

/// The plugins' experts over this shard's episodes, each logged as it finishes.
fn experts(run: &Run) -> anyhow::Result<Report> {
    let r = run.request;
    let episodes = &run.planned[run.first_index..run.first_index + run.episodes];
    let log_path = r.out.join("episodes/expert.jsonl");
    let log = EpisodeLog::open(
        &log_path,
        (run.run_of)(serde_json::json!("expert")),
        r.resume,
    )?;
    stop_on_hang(r, &log_path, "expert", run.names);
    let pending: Vec<usize> = (0..episodes.len())
        .filter(|i| !log.done().contains_key(&(run.first_index + i)))
        .collect();
    let bar = progress_bar(pending.len() as u64, "eval");
    let cores = crate::parallel::cores();
    crate::plugins::prestart(run.sequence, pending.len(), cores);
    // What the workers read (the run record's closure is not theirs to share).
    let (sequence, names, first_index) = (run.sequence, run.names, run.first_index);
    let logged = crate::parallel::map(
        &pending,
        cores,
        |&i| {
            let o = run_expert(sequence, &episodes[i].spec(&r.task, r.camera), None);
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
        "expert",
        &r.task.name,
        r.seed,
        entries,
        run.names,
    ))
}

/// The evaluated policies as one report: the first's, the others its baselines (each
/// compared with it), their animations drawn and logged; and the episodes lost to plugin
/// faults in the baselines.
fn joined(evaluated: Vec<subject::Evaluated>) -> anyhow::Result<(Report, usize)> {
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

/// The log's earlier episodes and this run's, in episode order; an episode whose line could
/// not be written fails the run (its result would be lost to `--resume`).
fn finished(
    log: &EpisodeLog,
    new: Vec<(Logged, anyhow::Result<()>)>,
) -> anyhow::Result<Vec<EpisodeEntry>> {
    let mut all: BTreeMap<usize, EpisodeEntry> = log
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
fn stop_on_hang(r: &Request, log: &Path, policy: &str, names: &SegmentNames) {
    let (out, log, policy, task, seed, names) = (
        r.out.clone(),
        log.to_path_buf(),
        policy.to_string(),
        r.task.name.clone(),
        r.seed,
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
