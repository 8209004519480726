//! Model episodes in lockstep: up to `batch` episodes step their cells side by side, and
//! every inference that falls due in the same tick is served by one batched forward pass.
//!
//! A tick has two phases that never overlap, so the cores are never oversubscribed: the
//! cells (physics, cameras, the plugins' tests) step on the episode workers, one per core,
//! then libtorch runs the forward pass on its own pool. With `batch` 1 this is the episode
//! loop one episode at a time, exactly as before batching (the same operations in the same
//! order); a larger batch may round differently in the forward pass, so its results are
//! deterministic for a given seed and batch, not identical to batch 1's.

use crate::cell::CameraNoise;
use crate::episode::{Inference, ModelEpisode, ModelPolicy, Outcome, Tick};
use crate::eval::PlannedEpisode;
use crate::eval::video::EpisodeVideo;
use crate::plugins::Plugin;
use crate::task::Task;

/// One episode in flight.
struct Slot<'s, 'p> {
    /// Its number in the run.
    index: usize,
    episode: ModelEpisode<'s, 'p>,
    video: Option<EpisodeVideo>,
    /// Why its animation could not be drawn, if a frame failed.
    video_error: Option<String>,
}

impl Slot<'_, '_> {
    fn observe<'a>(
        video: &'a mut Option<EpisodeVideo>,
        error: &'a mut Option<String>,
    ) -> impl FnMut(&crate::episode::Seen) + 'a {
        move |seen| {
            if let Some(v) = video.as_mut()
                && let Err(e) = v.push(seen)
            {
                error.get_or_insert(e.to_string());
            }
        }
    }
}

/// Run the planned episodes (each with its number in the run) under the model, `batch` at a
/// time in lockstep, handing each to `on_done` as it finishes; those numbered below
/// `videos` are also drawn, frame by frame, for the report.
#[allow(clippy::too_many_arguments)]
pub fn run(
    sequence: &[&Plugin],
    policy: &ModelPolicy,
    task: &Task,
    episodes: &[(usize, &PlannedEpisode)],
    camera: CameraNoise,
    videos: usize,
    batch: usize,
    mut on_done: impl FnMut(usize, Outcome, Vec<Inference>, Option<EpisodeVideo>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let skills: Vec<String> = match policy.model.kind {
        backbone::PolicyKind::Must => sequence.iter().map(|p| p.name().to_string()).collect(),
        backbone::PolicyKind::SingleHead => Vec::new(),
    };
    let specs: Vec<_> = episodes.iter().map(|(_, e)| e.spec(task, camera)).collect();
    let workers = crate::parallel::cores();
    let finish = |slot: Slot, result| {
        let (outcome, log) = slot.episode.finish(result);
        // A frame that could not be drawn costs the animation, never the episode.
        let video = match slot.video_error {
            Some(err) => {
                eprintln!("warning: episode {}'s animation: {err}", slot.index);
                None
            }
            None => slot.video,
        };
        (slot.index, outcome, log, video)
    };
    let mut next = 0;
    let mut active: Vec<Slot> = Vec::new();
    loop {
        // Fill the batch with episodes that start and reach their first inference.
        while active.len() < batch.max(1) && next < episodes.len() {
            let (index, e) = episodes[next];
            let spec = &specs[next];
            next += 1;
            let episode = match ModelEpisode::start(sequence, policy, spec) {
                Ok(ep) => ep,
                Err(outcome) => {
                    on_done(index, outcome, Vec::new(), None)?;
                    continue;
                }
            };
            let video = (index < videos).then(|| {
                let title = format!("{} {} seed {}", e.object.name(), e.goal.name(), e.seed);
                EpisodeVideo::new(skills.clone(), policy.selector.thresholds().to_vec(), title)
            });
            let mut slot = Slot {
                index,
                episode,
                video,
                video_error: None,
            };
            match slot.episode.advance() {
                Tick::Infer => active.push(slot),
                Tick::Done(result) => {
                    let (i, o, l, v) = finish(slot, result);
                    on_done(i, o, l, v)?
                }
            }
        }
        if active.is_empty() {
            return Ok(());
        }
        // The cells' phase: every episode renders what it sees.
        let slots: Vec<&mut Slot> = active.iter_mut().collect();
        let looks = crate::parallel::map_owned(slots, workers, |s| s.episode.look());
        // The model's phase: one forward pass for the whole tick.
        let rows = policy.forward(&looks.iter().collect::<Vec<_>>());
        // The cells' phase again: each episode takes its row and steps to its next inference.
        let work: Vec<(usize, (&mut Slot, _))> =
            active.iter_mut().zip(looks).enumerate().collect();
        let ticks = crate::parallel::map_owned(work, workers, |(row, (s, look))| {
            let mut observe = Slot::observe(&mut s.video, &mut s.video_error);
            s.episode.infer(look, &rows, row, &mut observe)
        });
        // Episodes that ended leave the batch, in order; the others wait for the next tick.
        let mut kept = Vec::with_capacity(active.len());
        for (slot, tick) in active.into_iter().zip(ticks) {
            match tick {
                Tick::Infer => kept.push(slot),
                Tick::Done(result) => {
                    let (i, o, l, v) = finish(slot, result);
                    on_done(i, o, l, v)?
                }
            }
        }
        active = kept;
    }
}
