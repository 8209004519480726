//! Model episodes at their own pace, under the plain-Rust engine.
//!
//! A row's numbers do not depend on the rows beside it under that engine, so nothing an
//! episode does depends on which episodes share its forward passes, or when. The episodes
//! in flight then wait in one queue: a free worker takes the first, runs one inference
//! interval of it (render what it sees, a forward pass of its row, step the cell to the
//! next inference) and puts it back at the end. No worker waits for another at a tick's
//! end, which in lockstep costs most where a few long episodes are left: five episodes on
//! two cores step three against two each tick, here five at two fifths of a core each.
//!
//! The reports are those of lockstep, episode for episode. Episodes finish in an order that
//! depends on timing, so they are handed on in the order they were asked for: the log's
//! lines are then the same from run to run too.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, mpsc};
use std::time::{Duration, Instant};

use crate::cell::CameraNoise;
use crate::episode::{EpisodeSpec, Inference, ModelEpisode, ModelPolicy, Outcome, Tick};
use crate::eval::PlannedEpisode;
use crate::eval::video::EpisodeVideo;
use crate::plugins::Plugin;
use crate::task::Task;

use super::lockstep::{Timing, animation};
use crate::episode::Shared;

/// An episode waiting for a worker.
enum Job<'s> {
    /// Not started yet: its number in the run, and its animation if it has one.
    Start(usize, Option<EpisodeVideo>),
    /// Due for its next inference (boxed: an episode in flight is large, a start small).
    Next(Box<Running<'s>>),
}

struct Running<'s> {
    index: usize,
    episode: ModelEpisode<'s>,
    video: Option<EpisodeVideo>,
}

/// A finished episode, for the caller's thread.
type Finished = (usize, Outcome, Vec<Inference>, Option<EpisodeVideo>);

/// The queue the workers share, and whether the run is over.
struct Queue<'s> {
    jobs: Mutex<(VecDeque<Job<'s>>, bool)>,
    ready: Condvar,
}

impl<'s> Queue<'s> {
    fn push(&self, job: Job<'s>) {
        let mut q = self.jobs.lock().unwrap_or_else(|e| e.into_inner());
        q.0.push_back(job);
        self.ready.notify_one();
    }

    /// The next job, waiting for one; `None` once the run is over.
    fn pop(&self) -> Option<Job<'s>> {
        let mut q = self.jobs.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some(job) = q.0.pop_front() {
                return Some(job);
            }
            if q.1 {
                return None;
            }
            q = self.ready.wait(q).unwrap_or_else(|e| e.into_inner());
        }
    }

    fn close(&self) {
        self.jobs.lock().unwrap_or_else(|e| e.into_inner()).1 = true;
        self.ready.notify_all();
    }
}

/// The time the workers spent, summed: in forward passes, and in everything else.
#[derive(Default)]
struct Spent {
    passes: usize,
    model: Duration,
    cells: Duration,
}

/// [`super::lockstep::run`]'s contract, at each episode's own pace: runs the episodes
/// numbered `wanted` and hands each to `on_done` as it finishes (on this thread).
#[allow(clippy::too_many_arguments)]
pub fn run(
    sequence: &[&Plugin],
    policy: &ModelPolicy,
    task: &Task,
    planned: &[PlannedEpisode],
    wanted: &[usize],
    camera: CameraNoise,
    videos: usize,
    in_flight: usize,
    mut on_done: impl FnMut(usize, Outcome, Vec<Inference>, Option<EpisodeVideo>) -> anyhow::Result<()>,
) -> anyhow::Result<Timing> {
    let started = Instant::now();
    let specs: std::collections::BTreeMap<usize, EpisodeSpec> = wanted
        .iter()
        .map(|&i| (i, planned[i].spec(task, camera)))
        .collect();
    let workers = crate::parallel::cores().max(1);
    let queue = Queue {
        jobs: Mutex::new((VecDeque::new(), false)),
        ready: Condvar::new(),
    };
    let spent = Mutex::new(Spent::default());
    let (finished, arrivals) = mpsc::channel::<Finished>();
    let shared = Shared::new(policy);
    let job = |index: usize| {
        let video = (index < videos).then(|| animation(sequence, policy, &planned[index]));
        Job::Start(index, video)
    };
    let mut next = wanted.iter().copied();
    let mut flying = 0;
    for index in next.by_ref().take(in_flight.max(1)) {
        queue.push(job(index));
        flying += 1;
    }
    let result = std::thread::scope(|s| {
        for _ in 0..workers {
            let (queue, spent, finished, shared, specs) =
                (&queue, &spent, finished.clone(), &shared, &specs);
            s.spawn(move || {
                while let Some(job) = queue.pop() {
                    let t = Instant::now();
                    let mut model = Duration::ZERO;
                    let work = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        work(job, sequence, shared.get(), specs, &mut model)
                    }));
                    let work = match work {
                        Ok(w) => w,
                        Err(panic) => {
                            // The run is over: the other workers stop, and the panic goes on
                            // to the caller when the scope ends.
                            queue.close();
                            std::panic::resume_unwind(panic);
                        }
                    };
                    {
                        let mut sp = spent.lock().unwrap_or_else(|e| e.into_inner());
                        sp.passes += usize::from(!model.is_zero());
                        sp.model += model;
                        sp.cells += t.elapsed().saturating_sub(model);
                    }
                    match work {
                        Ok(r) => queue.push(Job::Next(r)),
                        Err(done) => {
                            if finished.send(*done).is_err() {
                                return;
                            }
                        }
                    }
                }
            });
        }
        drop(finished);
        // This thread hands finished episodes on and keeps the queue full.
        // Finished episodes go on in the order they were asked for, so that the log's
        // lines do not depend on timing; the queue is refilled as each one arrives.
        let mut outcome = Ok(());
        let mut due = wanted.iter().copied().peekable();
        let mut arrived = std::collections::BTreeMap::new();
        while flying > 0 {
            let Ok(done) = arrivals.recv() else {
                break;
            };
            flying -= 1;
            arrived.insert(done.0, done);
            while let Some((index, o, log, video)) = due.peek().and_then(|i| arrived.remove(i)) {
                due.next();
                if outcome.is_ok() {
                    outcome = on_done(index, o, log, video);
                }
            }
            if outcome.is_ok()
                && let Some(index) = next.next()
            {
                queue.push(job(index));
                flying += 1;
            }
        }
        queue.close();
        outcome
    });
    result?;
    let spent = spent.into_inner().unwrap_or_else(|e| e.into_inner());
    Ok(Timing {
        episodes: wanted.len(),
        passes: spent.passes,
        inferences: spent.passes,
        cells: spent.cells / workers as u32,
        model: spent.model / workers as u32,
        wall: started.elapsed(),
    })
}

/// One job's work: an episode starts and runs to its first inference, or takes the
/// inference that is due (its forward pass's time added to `model`) and runs to its next.
/// `Ok`: it waits for another; `Err`: it is over.
fn work<'s, 'p>(
    job: Job<'s>,
    sequence: &'s [&'s Plugin],
    policy: &'p ModelPolicy<'p>,
    specs: &'s std::collections::BTreeMap<usize, EpisodeSpec<'s>>,
    model: &mut Duration,
) -> Result<Box<Running<'s>>, Box<Finished>> {
    let (mut r, tick) = match job {
        Job::Start(index, video) => {
            match ModelEpisode::start(sequence, &policy.setup(), &specs[&index]) {
                Ok(episode) => {
                    let mut r = Box::new(Running {
                        index,
                        episode,
                        video,
                    });
                    let tick = r.episode.advance();
                    (r, tick)
                }
                Err(outcome) => return Err(Box::new((index, *outcome, Vec::new(), video))),
            }
        }
        Job::Next(mut r) => {
            let look = policy.steering().look(&r.episode);
            let t = Instant::now();
            let decided = policy.decide([&mut r.episode], vec![look]).remove(0);
            *model += t.elapsed();
            let video = &mut r.video;
            let mut observe = |seen: &crate::episode::Seen| {
                if let Some(v) = video.as_mut() {
                    v.push(seen);
                }
            };
            let tick = r.episode.infer(decided, &mut observe);
            (r, tick)
        }
    };
    match tick {
        Tick::Infer => Ok(r),
        Tick::Done(result) => {
            let (outcome, log) = r.episode.finish(result);
            Err(Box::new((r.index, outcome, log, r.video.take())))
        }
    }
}
