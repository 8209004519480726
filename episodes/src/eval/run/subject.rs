//! One policy's part of a run, whatever computes its inferences (a model in this process,
//! or a policy server): its episode log, animations, progress plots and report.

use std::collections::BTreeMap;
use std::path::Path;
use std::thread::JoinHandle;

use super::Run;
use crate::episode::{Inference, Outcome};
use crate::eval::log::{EpisodeLog, Logged};
use crate::eval::model::progress_plot;
use crate::eval::video::EpisodeVideo;
use crate::eval::{ClosedLoop, EpisodeEntry, Figure, Report, Timing, progress_bar};
use crate::fsutil::create_dir;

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
    let r = run.request;
    let log_path = r.out.join(format!("episodes/model-{m}.jsonl"));
    let log = EpisodeLog::open(&log_path, (run.run_of)(subject.policy), r.resume)?;
    super::stop_on_hang(r, &log_path, &subject.label, run.names);
    // Files are named by the episode's number in the whole run, and by the
    // model's place on the command line when two models are of one kind.
    let kind = match m {
        0 => subject.kind.name().to_string(),
        m => format!("{}-{m}", subject.kind.name()),
    };
    let video_file = |i: usize, goal: &str| format!("videos/{kind}-{i:02}-{goal}.gif");
    // Numbers in the whole run: a block may hold another shard's episodes too.
    let pending: Vec<usize> = (0..run.episodes)
        .map(|i| run.first_index + i)
        .filter(|i| !log.done().contains_key(i))
        .collect();
    let bar = progress_bar(
        pending.len() as u64,
        &format!("eval {}", subject.kind.name()),
    );
    let mut logged = Vec::new();
    let mut drawing = Vec::new();
    let timing = run_episodes(&pending, &mut |i, o, inferences, video| {
        let mut l = Logged {
            index: i,
            entry: EpisodeEntry::of(&o, inferences, run.names),
            frames: None,
        };
        match video {
            Some(video) => {
                create_dir(&r.out.join("videos"))?;
                let path = r.out.join(video_file(i, o.goal.name()));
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
    bar.finish_and_clear();
    eprintln!("{}: {timing}", subject.label);
    let done: Vec<Logged> = {
        let mut all: BTreeMap<usize, Logged> = log.done().clone();
        for (l, written) in logged {
            written?;
            all.insert(l.index, l);
        }
        all.into_values().collect()
    };
    let mut figures: Vec<Figure> = done
        .iter()
        .filter(|l| l.frames.is_some())
        .map(|l| Figure {
            file: video_file(l.index, &l.entry.goal),
            episode: l.index,
            seed: l.entry.seed,
            frames: l.frames,
        })
        .collect();
    if subject.kind == engine::PolicyKind::Must {
        figures.extend(progress_plots(run, &kind, &done)?);
    }
    let entries = done.into_iter().map(|l| l.entry).collect();
    let mut report = Report::from_entries(&subject.label, &r.task.name, r.seed, entries, run.names);
    report.closed_loop = Some(subject.closed_loop);
    report.device = Some(subject.device);
    figures.sort_by_key(|f| (f.episode, f.frames.is_none()));
    report.figures = figures;
    Ok(Evaluated {
        report,
        log,
        unwritten: drawing,
    })
}

/// The progress plots of the run's first episodes among `done`, named after the policy
/// (`kind`).
fn progress_plots(run: &Run, kind: &str, done: &[Logged]) -> anyhow::Result<Vec<Figure>> {
    let plots = run.request.out.join("plots");
    create_dir(&plots)?;
    let skills: Vec<String> = run.sequence.iter().map(|p| p.name().to_string()).collect();
    let mut figures = Vec::new();
    for l in done.iter().filter(|l| l.index < run.request.plots) {
        let (i, e) = (l.index, &l.entry);
        let name = format!("{kind}-{i:02}-{}.png", e.goal);
        plot_episode(e, i, &skills, &plots.join(&name))?;
        figures.push(Figure {
            file: format!("plots/{name}"),
            episode: i,
            seed: e.seed,
            frames: None,
        });
    }
    Ok(figures)
}

/// Episode number `i`'s progress plot, titled with its goal, what disturbed it and how it
/// ended.
fn plot_episode(e: &EpisodeEntry, i: usize, skills: &[String], path: &Path) -> anyhow::Result<()> {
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
        skills,
        e.total_steps,
        &title,
        e.disturbance.as_ref(),
        path,
    )
}
