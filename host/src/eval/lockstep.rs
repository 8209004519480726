//! Model episodes in lockstep: episodes step their cells side by side, and the inferences of
//! one block of episodes that fall due in the same tick are served by one batched forward
//! pass.
//!
//! A tick has two phases that never overlap, so the cores are never oversubscribed: the
//! cells (physics, cameras, the plugins' tests) step on the episode workers, one per core,
//! then libtorch runs the forward passes on its own pool. A block is `batch` consecutive
//! episodes of the run's plan, and its episodes share their forward passes from start to
//! end, so an episode's course depends on its block alone: a shard or a resumed run gives
//! the whole run's episodes exactly. With `batch` 1 every episode runs as it did before
//! batching (the same operations in the same order); a larger batch may round differently
//! in the forward pass, so its results are deterministic for a given seed and batch, not
//! identical to batch 1's.

use std::time::{Duration, Instant};

use crate::cell::CameraNoise;
use crate::episode::{Inference, ModelEpisode, ModelPolicy, Outcome, Tick};
use crate::eval::PlannedEpisode;
use crate::eval::video::EpisodeVideo;
use crate::plugins::Plugin;
use crate::task::Task;

/// One episode in flight.
struct Slot<'s, 'p> {
    /// Its number in the run, and its block's.
    index: usize,
    block: usize,
    /// The worker that steps it, every tick (its isolated plugins' children share that
    /// worker's core).
    worker: usize,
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

/// Each episode on its own worker when plugins run out of process (their children follow
/// the worker's core, and moving them every tick would cost more than an even load gains);
/// on whichever worker is free otherwise.
fn on_workers<T: Send, R: Send>(
    items: Vec<T>,
    on: &[usize],
    workers: usize,
    f: impl Fn(T) -> R + Sync,
) -> Vec<R> {
    if crate::plugins::isolate::in_use() {
        crate::parallel::map_owned_on(items, on, workers, f)
    } else {
        crate::parallel::map_owned(items, workers, f)
    }
}

/// Where a lockstep run's time went, for sizing an evaluation budget: the cells' phases
/// (physics, cameras, the plugins' tests) against the model's (its forward passes).
#[derive(Clone, Copy, Debug, Default)]
pub struct Timing {
    pub episodes: usize,
    /// Forward passes (ticks) and the inferences they served.
    pub passes: usize,
    pub inferences: usize,
    pub cells: Duration,
    pub model: Duration,
    pub wall: Duration,
}

impl std::fmt::Display for Timing {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "{} episodes in {:.1} s ({:.1} a second): {} forward passes of {:.1} inferences on average; cells {:.1} s, model {:.1} s",
            self.episodes,
            self.wall.as_secs_f64(),
            self.episodes as f64 / self.wall.as_secs_f64().max(1e-9),
            self.passes,
            self.inferences as f64 / self.passes.max(1) as f64,
            self.cells.as_secs_f64(),
            self.model.as_secs_f64(),
        )
    }
}

/// Episodes in flight at once, in whole blocks (at least two): enough to keep both phases
/// busy as blocks thin out, few enough that the cells stay small in memory.
fn in_flight(batch: usize) -> usize {
    (2 * batch).max(48)
}

/// Run the episodes numbered `wanted` of the run's plan `planned` under the model, handing
/// each to `on_done` as it finishes; those numbered below `videos` are also drawn, frame by
/// frame, for the report. Returns where the time went.
///
/// The plan is cut into blocks of `batch` consecutive episodes, and a block's episodes
/// always start together and share every forward pass until each ends: an episode's course
/// then depends only on its block, never on which other episodes a run, a shard or a resumed
/// run happens to hold. A block with any wanted episode runs whole; the episodes it holds
/// beyond `wanted` (another shard's, or ones a resumed run already has) are run for their
/// part in the forward passes and dropped. Several blocks are in flight at once, each with
/// its own forward passes.
#[allow(clippy::too_many_arguments)]
pub fn run(
    sequence: &[&Plugin],
    policy: &ModelPolicy,
    task: &Task,
    planned: &[PlannedEpisode],
    wanted: &[usize],
    camera: CameraNoise,
    videos: usize,
    batch: usize,
    mut on_done: impl FnMut(usize, Outcome, Vec<Inference>, Option<EpisodeVideo>) -> anyhow::Result<()>,
) -> anyhow::Result<Timing> {
    let started = Instant::now();
    let batch = batch.max(1);
    let mut timing = Timing {
        episodes: wanted.len(),
        ..Timing::default()
    };
    let skills: Vec<String> = match policy.model.kind {
        backbone::PolicyKind::Must => sequence.iter().map(|p| p.name().to_string()).collect(),
        backbone::PolicyKind::SingleHead => Vec::new(),
    };
    let is_wanted: std::collections::BTreeSet<usize> = wanted.iter().copied().collect();
    let mut blocks: Vec<usize> = wanted.iter().map(|&i| i / batch).collect();
    blocks.sort_unstable();
    blocks.dedup();
    let specs: std::collections::BTreeMap<usize, _> = blocks
        .iter()
        .flat_map(|&b| b * batch..((b + 1) * batch).min(planned.len()))
        .map(|i| (i, planned[i].spec(task, camera)))
        .collect();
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
    let mut done = |i: usize, o: Outcome, l: Vec<Inference>, v: Option<EpisodeVideo>| {
        if is_wanted.contains(&i) {
            on_done(i, o, l, v)
        } else {
            Ok(())
        }
    };
    let mut next_block = 0;
    let mut active: Vec<Slot> = Vec::new();
    loop {
        let cells = Instant::now();
        // Start whole blocks while there is room; each episode runs to its first inference.
        while next_block < blocks.len()
            && (active.is_empty() || active.len() + batch <= in_flight(batch))
        {
            let block = blocks[next_block];
            next_block += 1;
            for index in block * batch..((block + 1) * batch).min(planned.len()) {
                let e = &planned[index];
                let episode = match ModelEpisode::start(sequence, policy, &specs[&index]) {
                    Ok(ep) => ep,
                    Err(outcome) => {
                        done(index, outcome, Vec::new(), None)?;
                        continue;
                    }
                };
                let video = (index < videos && is_wanted.contains(&index)).then(|| {
                    let title = format!("{} {} seed {}", e.object.name(), e.goal.name(), e.seed);
                    EpisodeVideo::new(skills.clone(), policy.selector.thresholds().to_vec(), title)
                });
                // The worker with the fewest episodes in flight, the first of equals.
                let worker = (0..workers)
                    .min_by_key(|&w| active.iter().filter(|s| s.worker == w).count())
                    .unwrap_or(0);
                let mut slot = Slot {
                    index,
                    block,
                    worker,
                    episode,
                    video,
                    video_error: None,
                };
                match slot.episode.advance() {
                    Tick::Infer => active.push(slot),
                    Tick::Done(result) => {
                        let (i, o, l, v) = finish(slot, result);
                        done(i, o, l, v)?
                    }
                }
            }
        }
        if active.is_empty() {
            timing.cells += cells.elapsed();
            timing.wall = started.elapsed();
            return Ok(timing);
        }
        // The cells' phase: every episode renders what it sees.
        let on: Vec<usize> = active.iter().map(|s| s.worker).collect();
        let slots: Vec<&mut Slot> = active.iter_mut().collect();
        let looks = on_workers(slots, &on, workers, |s| s.episode.look());
        timing.cells += cells.elapsed();
        // The model's phase, block by block: one pass of the backbone and ρ, ProGSS's
        // choice for each episode, then one pass of each head some episode chose.
        let model = Instant::now();
        let mut decided = Vec::with_capacity(active.len());
        let mut first = 0;
        while first < active.len() {
            let block = active[first].block;
            let end = first
                + active[first..]
                    .iter()
                    .take_while(|s| s.block == block)
                    .count();
            timing.passes += 1;
            timing.inferences += end - first;
            let episodes = active[first..end].iter_mut().map(|s| &mut s.episode);
            decided.extend(policy.decide(episodes, &looks[first..end]));
            first = end;
        }
        timing.model += model.elapsed();
        let cells = Instant::now();
        // The cells' phase again: each episode takes its chunk and steps to its next inference.
        let work: Vec<_> = active.iter_mut().zip(looks).zip(decided).collect();
        let ticks = on_workers(work, &on, workers, |((s, look), (choice, chunk))| {
            let mut observe = Slot::observe(&mut s.video, &mut s.video_error);
            match choice {
                Ok(choice) => s.episode.infer(look, choice, &chunk, &mut observe),
                Err(stop) => Tick::Done(Err(stop)),
            }
        });
        // Episodes that ended leave their block, in order; the others wait for the next tick.
        let mut kept = Vec::with_capacity(active.len());
        for (slot, tick) in active.into_iter().zip(ticks) {
            match tick {
                Tick::Infer => kept.push(slot),
                Tick::Done(result) => {
                    let (i, o, l, v) = finish(slot, result);
                    done(i, o, l, v)?
                }
            }
        }
        active = kept;
        timing.cells += cells.elapsed();
    }
}
