//! Model episodes in lockstep: episodes step their cells side by side, and the inferences of
//! one block of episodes that fall due in the same tick are served by one batched forward
//! pass.
//!
//! Under libtorch a tick has two phases that never overlap, so the cores are never
//! oversubscribed: the cells (physics, cameras, the plugins' tests) step on the episode
//! workers, one per core, then the blocks' forward passes run side by side, one per core
//! with one libtorch thread each (a lone pass runs on libtorch's own threads). A block is
//! `batch` consecutive episodes of the run's plan, and its episodes share their forward
//! passes from start to end, so an episode's course depends on its block alone: a shard or
//! a resumed run gives the whole run's episodes exactly. With `batch` 1 every episode runs
//! as it did before batching (the same operations in the same order); a larger batch may
//! round differently in the forward pass, so its results are deterministic for a given
//! seed and batch, not identical to batch 1's.
//!
//! Under the plain-Rust engine (the default on the CPU) a row's numbers do not depend on
//! the rows beside it, so no episode needs its block: they run at their own pace from one
//! queue instead (the `free` module).

use std::collections::{BTreeMap, BTreeSet};
use std::ops::Range;
use std::time::{Duration, Instant};

use crate::cell::CameraNoise;

use crate::episode::{
    EpisodeSpec, Inference, Inferred, Look, LoopSetup, ModelEpisode, ModelPolicy, Outcome, Shared,
    Stop, Tick,
};
use crate::eval::PlannedEpisode;
use crate::eval::video::EpisodeVideo;
use crate::plugins::Plugin;
use crate::task::Task;

/// One episode in flight.
struct Slot<'s> {
    /// Its number in the run, and its block's.
    index: usize,
    block: usize,
    /// The worker that stepped it last, which steps it again unless the load moves it (its
    /// isolated plugins' children follow that worker's core).
    worker: usize,
    episode: ModelEpisode<'s>,
    video: Option<EpisodeVideo>,
}

impl Slot<'_> {
    fn observe(video: &mut Option<EpisodeVideo>) -> impl FnMut(&crate::episode::Seen) + '_ {
        move |seen| {
            if let Some(v) = video.as_mut() {
                v.push(seen);
            }
        }
    }
}

/// Each episode on its own worker when plugins run out of process (their children follow
/// the worker's core, and moving them every phase would cost more than an even load gains:
/// a worker takes another's episode only when its own are done, and keeps it after); on
/// whichever worker is free otherwise. `f` is told the worker the episode is on now.
fn on_workers<T: Send, R: Send>(
    items: Vec<T>,
    on: &[usize],
    workers: usize,
    f: impl Fn(T, usize) -> R + Sync,
) -> Vec<R> {
    if crate::plugins::isolate::in_use() {
        crate::parallel::map_owned_on(items, on, workers, f)
    } else {
        let items: Vec<(T, usize)> = items.into_iter().zip(on.iter().copied()).collect();
        crate::parallel::map_owned(items, workers, |(t, w)| f(t, w))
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

/// What [`ModelPolicy::decide`] gives one episode.
type Decided = Result<Inferred, Stop>;

/// The forward passes of one tick, one per block (`passes`: each block's rows of `active`),
/// results in row order. Two or more run side by side, a core each with one libtorch
/// thread: at the few dozen rows of a pass libtorch's threads mostly wait on each other,
/// and spin on into the cells' phase. A lone pass runs on libtorch's threads. A pass gives
/// the same numbers either way, so the choice never changes a result.
fn decide_passes(
    policy: &ModelPolicy,
    active: &mut [Slot],
    looks: Vec<Look>,
    passes: &[Range<usize>],
    workers: usize,
) -> Vec<Decided> {
    let decide = |slots: &mut [Slot], looks: Vec<Look>| {
        policy.decide(slots.iter_mut().map(|s| &mut s.episode), looks)
    };
    // Each pass's looks (the passes are consecutive rows, in order).
    let mut looks = looks.into_iter();
    let mut looks: Vec<Option<Vec<Look>>> = passes
        .iter()
        .map(|p| Some(looks.by_ref().take(p.len()).collect()))
        .collect();
    if passes.len() < 2 || workers < 2 {
        return passes
            .iter()
            .zip(&mut looks)
            .flat_map(|(p, l)| decide(&mut active[p.clone()], l.take().expect("each pass once")))
            .collect();
    }
    // Each pass's rows apart; the largest passes first, each to the least loaded core.
    let mut rows: Vec<Option<&mut [Slot]>> = Vec::with_capacity(passes.len());
    let mut rest = active;
    for p in passes {
        let (these, more) = rest.split_at_mut(p.len());
        rows.push(Some(these));
        rest = more;
    }
    let mut order: Vec<usize> = (0..passes.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(passes[i].len()));
    // Per core: its rows in all, and its passes (each numbered, with its rows).
    type Passes<'a, 's> = Vec<(usize, &'a mut [Slot<'s>], Vec<Look>)>;
    let mut cores: Vec<(usize, Passes)> = (0..workers).map(|_| (0, Vec::new())).collect();
    for i in order {
        let core = cores
            .iter_mut()
            .min_by_key(|c| c.0)
            .expect("two cores or more");
        core.0 += passes[i].len();
        core.1.push((
            i,
            rows[i].take().expect("each pass once"),
            looks[i].take().expect("each pass once"),
        ));
    }
    let threads = crate::device::LibtorchThreads::save();
    let shared = Shared::new(policy);
    let mut decided: Vec<Option<Vec<Decided>>> = (0..passes.len()).map(|_| None).collect();
    std::thread::scope(|s| {
        let handles: Vec<_> = cores
            .into_iter()
            .filter(|c| !c.1.is_empty())
            .map(|(_, work)| {
                let shared = &shared;
                s.spawn(move || {
                    crate::device::with_one_libtorch_thread(|| {
                        work.into_iter()
                            .map(|(i, slots, looks)| {
                                let episodes = slots.iter_mut().map(|s| &mut s.episode);
                                (i, shared.get().decide(episodes, looks))
                            })
                            .collect::<Vec<_>>()
                    })
                })
            })
            .collect();
        for h in handles {
            for (i, d) in h.join().expect("a forward pass panicked") {
                decided[i] = Some(d);
            }
        }
    });
    threads.restore();
    decided
        .into_iter()
        .flat_map(|d| d.expect("every pass ran"))
        .collect()
}

/// The rows of each block in `active` (consecutive), one pass each.
fn block_passes(active: &[Slot]) -> Vec<Range<usize>> {
    let mut passes = Vec::new();
    let mut first = 0;
    while first < active.len() {
        let block = active[first].block;
        let end = first
            + active[first..]
                .iter()
                .take_while(|s| s.block == block)
                .count();
        passes.push(first..end);
        first = end;
    }
    passes
}

/// Even out the episodes in flight over the workers, moving as few as it takes (the last
/// ones of the busiest worker): episodes end at different ticks, and a worker left with
/// most of those still running would step them while the other cores wait. A moved
/// episode's isolated children follow it to its new worker's core on their next call.
fn rebalance(active: &mut [Slot], lanes: usize) {
    let mut load = vec![0usize; lanes];
    for s in active.iter() {
        load[s.worker % lanes] += 1;
    }
    loop {
        let busiest = (0..lanes).max_by_key(|&w| (load[w], std::cmp::Reverse(w)));
        let idlest = (0..lanes).min_by_key(|&w| (load[w], w));
        let (Some(hi), Some(lo)) = (busiest, idlest) else {
            return;
        };
        if load[hi] <= load[lo] + 1 {
            return;
        }
        let moved = active
            .iter_mut()
            .rev()
            .find(|s| s.worker % lanes == hi)
            .expect("the busiest worker has an episode");
        moved.worker = lo;
        load[hi] -= 1;
        load[lo] += 1;
    }
}

/// The empty animation of episode `e` under `policy`: its title, and the skills whose ρ it
/// plots (none for a single-head model) against their θ.
pub(super) fn animation(
    sequence: &[&Plugin],
    policy: &ModelPolicy,
    e: &PlannedEpisode,
) -> EpisodeVideo {
    animation_of(sequence, policy.model.kind, policy.selector.thresholds(), e)
}

/// [`animation`] of a policy of `kind` whose ProGSS uses `thresholds` (in this process or
/// a server's).
pub(super) fn animation_of(
    sequence: &[&Plugin],
    kind: engine::PolicyKind,
    thresholds: &[f32],
    e: &PlannedEpisode,
) -> EpisodeVideo {
    let skills: Vec<String> = match kind {
        engine::PolicyKind::Must => sequence.iter().map(|p| p.name().to_string()).collect(),
        engine::PolicyKind::SingleHead => Vec::new(),
    };
    let title = format!("{} {} seed {}", e.object.name(), e.goal.name(), e.seed);
    EpisodeVideo::new(skills, thresholds.to_vec(), title)
}

/// Episodes in flight at once, in whole blocks (at least two): enough to keep every core
/// busy as blocks thin out (each tick's passes share the cores), few enough that the cells
/// stay small in memory.
pub fn in_flight(batch: usize) -> usize {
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
    let is_wanted: BTreeSet<usize> = wanted.iter().copied().collect();
    let mut blocks: Vec<usize> = wanted.iter().map(|&i| i / batch).collect();
    blocks.sort_unstable();
    blocks.dedup();
    let specs: BTreeMap<usize, _> = blocks
        .iter()
        .flat_map(|&b| b * batch..((b + 1) * batch).min(planned.len()))
        .map(|i| (i, planned[i].spec(task, camera)))
        .collect();
    let workers = crate::parallel::cores();
    let (setup, steering) = (policy.setup(), policy.steering());
    let finish = |slot: Slot, result| {
        let (outcome, log) = slot.episode.finish(result);
        (slot.index, outcome, log, slot.video)
    };
    let mut done = |i: usize, o: Outcome, l: Vec<Inference>, v: Option<EpisodeVideo>| {
        if is_wanted.contains(&i) {
            on_done(i, o, l, v)
        } else {
            Ok(())
        }
    };
    let mut queue = Queue {
        blocks,
        next: 0,
        batch,
        planned,
        videos,
        is_wanted: &is_wanted,
    };
    let mut active: Vec<Slot> = Vec::new();
    loop {
        let cells = Instant::now();
        // Start whole blocks while there is room, side by side on the workers (a start
        // instantiates the skills, which for isolated plugins may mean starting processes);
        // each episode runs to its first inference.
        let lanes = workers.max(1);
        let starting = queue.starts(&active, lanes, |e| animation(sequence, policy, e));
        let started_slots = start_on_workers(starting, workers, sequence, &setup, &specs);
        for started in started_slots {
            match started {
                Ok((slot, Tick::Infer)) => active.push(slot),
                Ok((slot, Tick::Done(result))) => {
                    let (i, o, l, v) = finish(slot, result);
                    done(i, o, l, v)?
                }
                Err((index, outcome)) => done(index, *outcome, Vec::new(), None)?,
            }
        }
        if active.is_empty() {
            timing.cells += cells.elapsed();
            timing.wall = started.elapsed();
            return Ok(timing);
        }
        rebalance(&mut active, lanes);
        timing.inferences += active.len();
        // The cells' phase: every episode renders what it sees.
        let on: Vec<usize> = active.iter().map(|s| s.worker).collect();
        let slots: Vec<&mut Slot> = active.iter_mut().collect();
        let looks = on_workers(slots, &on, workers, |s, worker| {
            s.worker = worker;
            steering.look(&s.episode)
        });
        timing.cells += cells.elapsed();
        // The model's phase, block by block: one pass of the backbone and ρ, ProGSS's
        // choice for each episode, then one pass of each head some episode chose.
        let model = Instant::now();
        let passes = block_passes(&active);
        timing.passes += passes.len();
        let decided = decide_passes(policy, &mut active, looks, &passes, workers);
        timing.model += model.elapsed();
        let cells = Instant::now();
        // The cells' phase again: each episode takes its chunk and steps to its next
        // inference.
        let on: Vec<usize> = active.iter().map(|s| s.worker).collect();
        let work: Vec<_> = active.iter_mut().zip(decided).collect();
        let ticks = on_workers(work, &on, workers, |(s, decided), worker| {
            s.worker = worker;
            let mut observe = Slot::observe(&mut s.video);
            s.episode.infer(decided, &mut observe)
        });
        timing.cells += cells.elapsed();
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
    }
}

/// The episodes of `starting` started side by side on their workers, each run to its first
/// inference (or its end), or the outcome of one that could not start.
fn start_on_workers<'s>(
    starting: Vec<Start>,
    workers: usize,
    sequence: &'s [&'s Plugin],
    setup: &LoopSetup,
    specs: &'s BTreeMap<usize, EpisodeSpec<'s>>,
) -> Vec<Result<(Slot<'s>, Tick), (usize, Box<Outcome>)>> {
    let on: Vec<usize> = starting.iter().map(|s| s.2).collect();
    on_workers(
        starting,
        &on,
        workers,
        |(index, block, _, video), worker| {
            let episode = ModelEpisode::start(sequence, setup, &specs[&index])
                .map_err(|outcome| (index, outcome))?;
            let mut slot = Slot {
                index,
                block,
                worker,
                episode,
                video,
            };
            let tick = slot.episode.advance();
            Ok((slot, tick))
        },
    )
}

/// What one episode's start needs: its number, its block, its worker and its animation.
type Start = (usize, usize, usize, Option<EpisodeVideo>);

/// The blocks of the wanted episodes, in order, and the next to start.
struct Queue<'a> {
    blocks: Vec<usize>,
    next: usize,
    batch: usize,
    planned: &'a [PlannedEpisode],
    /// The first episodes, animated (those wanted).
    videos: usize,
    is_wanted: &'a BTreeSet<usize>,
}

impl Queue<'_> {
    /// The next whole blocks while there is room beside `active`, each episode on the
    /// worker of `lanes` with the fewest in flight (the first of equals).
    fn starts(
        &mut self,
        active: &[Slot],
        lanes: usize,
        animation: impl Fn(&PlannedEpisode) -> EpisodeVideo,
    ) -> Vec<Start> {
        let batch = self.batch;
        let mut starting = Vec::new();
        let mut load = vec![0usize; lanes];
        for s in active {
            load[s.worker % lanes] += 1;
        }
        // Room for another block: none in flight, or a whole block more fits.
        let room = |flying: usize| flying == 0 || flying + batch <= in_flight(batch);
        while self.next < self.blocks.len() && room(active.len() + starting.len()) {
            let block = self.blocks[self.next];
            self.next += 1;
            let first = block * batch;
            let end = (first + batch).min(self.planned.len());
            for (index, e) in (first..).zip(&self.planned[first..end]) {
                let video =
                    (index < self.videos && self.is_wanted.contains(&index)).then(|| animation(e));
                let worker = (0..lanes).min_by_key(|&w| load[w]).unwrap_or(0);
                load[worker] += 1;
                starting.push((index, block, worker, video));
            }
        }
        starting
    }
}
