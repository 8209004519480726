//! `must eval`'s run of one policy over the planned episodes, whatever computes its
//! inferences (a model in this process, or a policy server): its episode log, animations,
//! progress plots and report.

use std::thread::JoinHandle;

use super::eval::Args;
use crate::episode::{Inference, Outcome};
use crate::eval::log::{EpisodeLog, Logged};
use crate::eval::model::progress_plot;
use crate::eval::progress_bar;
use crate::eval::video::EpisodeVideo;
use crate::eval::{ClosedLoop, EpisodeEntry, Report, SegmentNames, Timing};
use crate::fsutil::create_dir;
use crate::plugins::Plugin;
use crate::task::Task;

/// The policy one log and one report are of.
pub(super) struct Subject {
    /// The report's name for it, e.g. `must (models/default)`.
    pub label: String,
    pub kind: engine::PolicyKind,
    pub closed_loop: ClosedLoop,
    /// What the log's run record says of it (`--resume` continues only the same).
    pub policy: serde_json::Value,
    pub device: String,
}

/// What every policy of a run shares.
#[derive(Clone, Copy)]
pub(super) struct Run<'a> {
    pub args: &'a Args,
    pub task: &'a Task,
    pub sequence: &'a [&'a Plugin],
    pub names: &'a SegmentNames,
    /// This shard's episodes, and the number of its first in the whole run.
    pub episodes: usize,
    pub first_index: usize,
    pub run_of: &'a dyn Fn(serde_json::Value) -> serde_json::Value,
}

/// One policy's run: its report, its log, and the episodes whose animations are still
/// being drawn (logged once they are written).
pub(super) struct Evaluated {
    pub report: Report,
    pub log: EpisodeLog,
    pub unwritten: Vec<(Logged, JoinHandle<anyhow::Result<usize>>)>,
}

/// A callback for each finished episode, in the order asked for.
pub(super) type OnDone<'a> =
    dyn FnMut(usize, Outcome, Vec<Inference>, Option<EpisodeVideo>) -> anyhow::Result<()> + 'a;

/// Run the episodes of `run` that policy number `m` (`subject`) has not logged yet, through
/// `run_episodes`, and draw and report them with those its log held.
pub(super) fn evaluate(
    run: &Run,
    m: usize,
    subject: Subject,
    run_episodes: impl FnOnce(&[usize], &mut OnDone) -> anyhow::Result<Timing>,
) -> anyhow::Result<Evaluated> {
    let Subject {
        label,
        kind: policy_kind,
        closed_loop: lp,
        policy,
        device,
    } = subject;
    let Run {
        args,
        task,
        sequence,
        names,
        episodes,
        first_index,
        run_of,
    } = *run;
    let log_path = args.out.join(format!("episodes/model-{m}.jsonl"));
    let log = EpisodeLog::open(&log_path, run_of(policy), args.resume)?;
    super::eval::stop_on_hang(&args.out, &log_path, &label, &task.name, args.seed, names);
    // Files are named by the episode's number in the whole run, and by the
    // model's place on the command line when two models are of one kind.
    let kind = match m {
        0 => policy_kind.name().to_string(),
        m => format!("{}-{m}", policy_kind.name()),
    };
    let video_file = |i: usize, goal: &str| format!("videos/{kind}-{i:02}-{goal}.gif");
    // Numbers in the whole run: a block may hold another shard's episodes too.
    let pending: Vec<usize> = (0..episodes)
        .map(|i| first_index + i)
        .filter(|i| !log.done().contains_key(i))
        .collect();
    let bar = progress_bar(
        pending.len() as u64,
        &format!("eval {}", policy_kind.name()),
    );
    let mut logged = Vec::new();
    let mut drawing = Vec::new();
    let timing = run_episodes(&pending, &mut |i, o, inferences, video| {
        let mut l = Logged {
            index: i,
            entry: EpisodeEntry::of(&o, inferences, names),
            frames: None,
        };
        match video {
            Some(video) => {
                create_dir(&args.out.join("videos"))?;
                let path = args.out.join(video_file(i, o.goal.name()));
                l.frames = Some(video.frames());
                let writer = std::thread::spawn(move || video.write(&path, 100));
                drawing.push((l.clone(), writer));
                logged.push((l, Ok(())));
            }
            None => {
                let written = log.append(&l);
                logged.push((l, written));
            }
        }
        bar.inc(1);
        Ok(())
    })?;
    let unwritten = drawing;
    bar.finish_and_clear();
    eprintln!("{label}: {timing}");
    let done: Vec<Logged> = {
        let mut all: std::collections::BTreeMap<usize, Logged> = log.done().clone();
        for (l, written) in logged {
            written?;
            all.insert(l.index, l);
        }
        all.into_values().collect()
    };
    let mut figures = Vec::new();
    for l in done.iter().filter(|l| l.frames.is_some()) {
        figures.push(crate::eval::Figure {
            file: video_file(l.index, &l.entry.goal),
            episode: l.index,
            seed: l.entry.seed,
            frames: l.frames,
        });
    }
    if policy_kind == engine::PolicyKind::Must {
        let plots = args.out.join("plots");
        create_dir(&plots)?;
        let skills: Vec<String> = sequence.iter().map(|p| p.name().to_string()).collect();
        for l in done.iter().filter(|l| l.index < args.plots) {
            let (i, e) = (l.index, &l.entry);
            let name = format!("{kind}-{i:02}-{}.png", e.goal);
            let verdict = if e.completed { "completed" } else { "failed" };
            let disturbed = e
                .disturbance
                .as_ref()
                .and_then(|d| Some(format!(", {} at step {}", d.kind.name(), d.step?)))
                .unwrap_or_default();
            let title = format!(
                "episode {i}, goal {}{disturbed}, {verdict} in {} steps",
                e.goal, e.total_steps
            );
            progress_plot(
                &e.inferences,
                &skills,
                e.total_steps,
                &title,
                e.disturbance.as_ref(),
                &plots.join(&name),
            )?;
            figures.push(crate::eval::Figure {
                file: format!("plots/{name}"),
                episode: i,
                seed: e.seed,
                frames: None,
            });
        }
    }
    let entries = done.into_iter().map(|l| l.entry).collect();
    let mut report = Report::from_entries(&label, &task.name, args.seed, entries, names);
    report.closed_loop = Some(lp);
    report.device = Some(device);
    figures.sort_by_key(|f| (f.episode, f.frames.is_none()));
    report.figures = figures;
    Ok(Evaluated {
        report,
        log,
        unwritten,
    })
}
