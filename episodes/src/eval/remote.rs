//! Model episodes whose inferences a policy server computes (`eval --policy remote`).
//!
//! The cells step here, one episode at a time on each worker, and each worker has its own
//! connection; an episode is one session. What the server returns is taken as the model in
//! process gives it (the same [`Inferred`]), so the episode runs as under `--policy model`,
//! and the episodes are handed on in the order asked for, as [`super::free`] does.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::cell::{CameraNoise, Image};
use crate::episode::{
    EpisodeSpec, Inference, Inferred, LoopSetup, ModelEpisode, Outcome, Sight, Stop, Tick,
};
use crate::eval::PlannedEpisode;
use crate::eval::lockstep::{Timing, animation_of};
use crate::eval::video::EpisodeVideo;
use crate::plugins::Plugin;
use crate::serve::Address;
use crate::serve::client::Client;
use crate::serve::protocol::{Goal, ImageInput, Observation, ToolState};
use crate::task::{GoalMode, Task};

/// A policy server, as the episodes use it.
pub struct Remote {
    pub address: Address,
    /// The task's skills, as each session is opened with.
    pub sequence: Vec<String>,
    /// The model's skills (its heads, in order) and ProGSS's θ per skill of the sequence.
    pub skills: Vec<String>,
    pub thresholds: Vec<f32>,
    pub kind: engine::PolicyKind,
    pub setup: LoopSetup,
}

type Finished = (usize, Outcome, Vec<Inference>, Option<EpisodeVideo>);

impl Remote {
    /// The server's inference for `sight` in `session`: a refusal that names the model (it
    /// diverged) ends the episode as it would in process; any other is the run's error.
    /// The images the model read are kept (cleaned here, as the server cleans them) only
    /// where the episode is `animated`: nothing else shows them.
    fn decide(
        &self,
        client: &mut Client,
        session: u64,
        sight: Sight,
        animated: bool,
    ) -> anyhow::Result<Result<Inferred, Stop>> {
        let Sight {
            step,
            tool,
            pick,
            pack,
        } = sight;
        let cleaned = |img: &Image| {
            let mut img = img.clone();
            crate::perception::clean(&mut img);
            img
        };
        let none = || Image { data: Vec::new() };
        let shown = if animated {
            (cleaned(&pick), cleaned(&pack))
        } else {
            (none(), none())
        };
        let observation = Observation {
            step: Some(step),
            pick: ImageInput::Height(pick),
            pack: ImageInput::Height(pack),
            tool: ToolState::of(&tool),
        };
        let d = match client.infer(session, observation)? {
            Ok(d) => d,
            Err(r) if r.field == "model" => return Ok(Err(Stop::Failed(r.message))),
            Err(r) => anyhow::bail!("the policy server at {}: {r}", self.address),
        };
        if d.chunk.len() < self.setup.infer_every {
            anyhow::bail!(
                "the policy server at {} sent a chunk of {} actions, fewer than the {} steps between inferences",
                self.address,
                d.chunk.len(),
                self.setup.infer_every
            );
        }
        let head = d
            .head
            .as_ref()
            .and_then(|h| self.skills.iter().position(|s| s == h))
            .unwrap_or(0);
        let first = d.chunk[0];
        Ok(Ok(Inferred {
            head,
            inference: Inference {
                step,
                chosen: d.skill,
                segment: d.segment,
                progress: d.progress,
                tool: tool.pose.pos,
                target: first.target.pos,
                suction: first.suction,
            },
            actions: d.chunk,
            pick: shown.0,
            pack: shown.1,
        }))
    }

    /// One episode, start to end, in a session of its own.
    fn episode(
        &self,
        client: &mut Client,
        sequence: &[&Plugin],
        spec: &EpisodeSpec,
        mut video: Option<EpisodeVideo>,
        server_time: &mut Duration,
    ) -> anyhow::Result<(Outcome, Vec<Inference>, Option<EpisodeVideo>)> {
        let mut episode = match ModelEpisode::start(sequence, &self.setup, spec) {
            Ok(e) => e,
            Err(out) => return Ok((*out, Vec::new(), None)),
        };
        let goal = match self.setup.goal_mode {
            GoalMode::Language => Goal::Corner(spec.goal),
            GoalMode::Image => Goal::Image(
                episode
                    .goal_image()
                    .cloned()
                    .expect("an episode whose goal is an image has one"),
            ),
        };
        let session = client
            .open(&self.sequence, goal)?
            .map_err(|r| anyhow::anyhow!("the policy server at {}: {r}", self.address))?
            .session;
        let animated = video.is_some();
        let mut observe = |seen: &crate::episode::Seen| {
            if let Some(v) = video.as_mut() {
                v.push(seen);
            }
        };
        let mut tick = episode.advance();
        let result = loop {
            match tick {
                Tick::Done(result) => break result,
                Tick::Infer => {
                    let t = Instant::now();
                    let decided = self.decide(client, session, episode.sight(), animated)?;
                    *server_time += t.elapsed();
                    tick = episode.infer(decided, &mut observe);
                }
            }
        };
        // A session the server freed already (idle) is closed all the same.
        let _ = client.close(session)?;
        let (outcome, log) = episode.finish(result);
        Ok((outcome, log, video))
    }
}

/// [`super::lockstep::run`]'s contract with the inferences from `remote`: runs the episodes
/// numbered `wanted` and hands each to `on_done` as it finishes, in the order asked for.
/// A server that cannot be reached, or that refuses a request, stops the run.
#[allow(clippy::too_many_arguments)]
pub fn run(
    sequence: &[&Plugin],
    remote: &Remote,
    task: &Task,
    planned: &[PlannedEpisode],
    wanted: &[usize],
    camera: CameraNoise,
    videos: usize,
    mut on_done: impl FnMut(usize, Outcome, Vec<Inference>, Option<EpisodeVideo>) -> anyhow::Result<()>,
) -> anyhow::Result<Timing> {
    let started = Instant::now();
    let workers = crate::parallel::cores().max(1).min(wanted.len().max(1));
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let (finished, arrivals) = mpsc::channel::<anyhow::Result<Finished>>();
    let waited = std::sync::Mutex::new(Duration::ZERO);
    let mut inferences = 0;
    let result = std::thread::scope(|s| {
        for _ in 0..workers {
            let (finished, next, stop, waited) = (finished.clone(), &next, &stop, &waited);
            s.spawn(move || {
                let mut client = match Client::connect(&remote.address) {
                    Ok(c) => c,
                    Err(e) => {
                        let _ = finished.send(Err(e));
                        return;
                    }
                };
                let mut server_time = Duration::ZERO;
                while !stop.load(Ordering::Relaxed) {
                    let Some(&index) = wanted.get(next.fetch_add(1, Ordering::Relaxed)) else {
                        break;
                    };
                    let e = &planned[index];
                    let video = (index < videos)
                        .then(|| animation_of(sequence, remote.kind, &remote.thresholds, e));
                    let spec = e.spec(task, camera);
                    let done = remote
                        .episode(&mut client, sequence, &spec, video, &mut server_time)
                        .map(|(o, log, video)| (index, o, log, video));
                    let failed = done.is_err();
                    if finished.send(done).is_err() || failed {
                        break;
                    }
                }
                *waited.lock().unwrap_or_else(|e| e.into_inner()) += server_time;
            });
        }
        drop(finished);
        let mut due = wanted.iter().copied().peekable();
        let mut arrived = std::collections::BTreeMap::new();
        let mut outcome = Ok(());
        for done in arrivals {
            match done {
                Ok(done) => {
                    arrived.insert(done.0, done);
                }
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    if outcome.is_ok() {
                        outcome = Err(e);
                    }
                    continue;
                }
            }
            while let Some((index, o, log, video)) = due.peek().and_then(|i| arrived.remove(i)) {
                due.next();
                inferences += log.len();
                if outcome.is_ok() {
                    outcome = on_done(index, o, log, video);
                    if outcome.is_err() {
                        stop.store(true, Ordering::Relaxed);
                    }
                }
            }
        }
        outcome
    });
    result?;
    let waited = waited.into_inner().unwrap_or_else(|e| e.into_inner()) / workers as u32;
    let wall = started.elapsed();
    Ok(Timing {
        episodes: wanted.len(),
        passes: inferences,
        inferences,
        cells: wall.saturating_sub(waited),
        model: waited,
        wall,
    })
}
