//! Closed-loop evaluation over goals × objects × episodes, and its reports.

mod compare;
mod disturbed;
mod free;
mod html;
mod lockstep;
pub mod log;
mod merge;
pub mod model;
mod output;
mod remote;
mod report;
pub mod run;
pub mod sequences;
pub mod stats;
mod text;
pub mod video;

pub use self::compare::{Comparison as Pooled, compare};
pub use self::disturbed::{Disturbed, SkillChoices, Tally};
pub use self::html::html;
pub use self::lockstep::{Timing, in_flight as episodes_in_flight};
pub use self::merge::{merge_folders, merge_reports};
pub use self::output::{
    PLUGIN_FAULT_EXIT, fault_status, print_summary, progress_bar, write_report,
};
pub use self::remote::{Remote, run as run_remote_episodes};
pub use self::report::{
    ClosedLoop, Comparison, EpisodeEntry, Figure, Report, SegmentNames, Summary, summarize,
};

use skill_api::Corner;

use crate::cell::{CameraNoise, ObjectKind};
pub use crate::episode::episode_seed;
use crate::episode::{EpisodeSpec, Outcome, run_expert};
use crate::plugins::Plugin;
use crate::task::Task;

/// One planned episode.
#[derive(Clone, Debug)]
pub struct PlannedEpisode {
    pub seed: u64,
    pub object: ObjectKind,
    pub goal: Corner,
    /// A fixed start (a recorded hand-over) in place of the first skill's sampled scene.
    pub scene: Option<skill_api::SceneSpec>,
    /// What the world does to it (`eval --disturb`).
    pub disturbance: Option<crate::episode::Disturbance>,
}

impl PlannedEpisode {
    /// What fixes this episode under `task`'s limits, seen through `camera`.
    pub fn spec<'a>(&'a self, task: &'a Task, camera: CameraNoise) -> EpisodeSpec<'a> {
        EpisodeSpec {
            seed: self.seed,
            object: &self.object.spec,
            goal: self.goal,
            step_limit: task.step_limit,
            hold_steps: task.hold_steps,
            obs_stride: 1,
            perturbation: crate::episode::Perturbation::NONE,
            redo: 0.0,
            camera,
            scene: self.scene,
            disturbance: self.disturbance,
            finish: &task.finish,
            region: crate::episode::RegionStart::draw(task, self.seed),
        }
    }
}

/// Every episode of an evaluation: per object, per goal, `per_goal` episodes.
pub fn plan(task: &Task, objects: &[ObjectKind], per_goal: u64, seed: u64) -> Vec<PlannedEpisode> {
    let mut out = Vec::new();
    for object in objects {
        for &goal in &task.goals {
            for i in 0..per_goal {
                out.push(PlannedEpisode {
                    seed: episode_seed(seed, object.name(), goal, i),
                    object: object.clone(),
                    goal,
                    scene: None,
                    disturbance: None,
                });
            }
        }
    }
    out
}

/// Segment names of the sequence's skills, for reports.
pub fn segment_names(sequence: &[&Plugin]) -> SegmentNames {
    sequence
        .iter()
        .map(|p| (p.name().to_string(), p.segments()))
        .collect()
}

/// Run the experts on every planned episode, on all cores.
pub fn run_experts(
    sequence: &[&Plugin],
    task: &Task,
    episodes: &[PlannedEpisode],
    camera: CameraNoise,
    progress: impl Fn() + Sync,
) -> Vec<Outcome> {
    crate::parallel::map(
        episodes,
        crate::parallel::cores(),
        |e| run_expert(sequence, &e.spec(task, camera), None),
        progress,
    )
}

/// Run the episodes numbered `wanted` of the run's plan `planned` under the model, handing
/// each to `on_done` as it finishes; those numbered below `videos` are also drawn for the
/// report. Under libtorch the episodes of a block of `batch` share every forward pass
/// (`lockstep`); the plain-Rust engine shares none, and runs each episode at its own pace
/// (`free`), up to as many in flight. Returns where the time went.
#[allow(clippy::too_many_arguments)]
pub fn run_model_episodes(
    sequence: &[&Plugin],
    policy: &crate::episode::ModelPolicy,
    task: &Task,
    planned: &[PlannedEpisode],
    wanted: &[usize],
    camera: CameraNoise,
    videos: usize,
    batch: usize,
    on_done: impl FnMut(
        usize,
        Outcome,
        Vec<crate::episode::Inference>,
        Option<video::EpisodeVideo>,
    ) -> anyhow::Result<()>,
) -> anyhow::Result<Timing> {
    if policy.model.engine() == crate::episode::Engine::Native {
        let flying = wanted.len().min(episodes_in_flight(batch));
        return free::run(
            sequence, policy, task, planned, wanted, camera, videos, flying, on_done,
        );
    }
    lockstep::run(
        sequence, policy, task, planned, wanted, camera, videos, batch, on_done,
    )
}
