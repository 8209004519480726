//! Episodes in the cell: running the experts through a task, and what gets recorded.

mod approach;
mod bind;
mod disturb;
mod ensemble;
pub mod handover;
#[cfg(feature = "libtorch")]
mod libtorch_passes;
mod loaded_model;
mod model_policy;
mod model_runner;
mod perturb;
mod record;
mod redo;
mod region;
mod runner;
mod score;
mod stop;
mod trajectory;
mod watchdog;

pub use self::bind::{
    Control, LoopOverrides, LoopSettings, SHIPPED_HYSTERESIS, SHIPPED_INFER_EVERY,
    SHIPPED_REWIND_AFTER, bind, rewind_window, shipped_closed_loop,
};
pub use self::disturb::{DisturbKind, Disturbance, Disturbances, Disturbed};
pub use self::ensemble::ChunkBuffer;
pub use self::handover::Handover;
pub use self::loaded_model::{Engine, LoadedModel, Net};
pub use self::model_policy::{Inference, ModelPolicy};
pub(crate) use self::model_policy::{Inferred, Look, Shared};
pub use self::model_runner::LoopSetup;
pub(crate) use self::model_runner::{ModelEpisode, Sight, Tick};
pub use self::model_runner::{Seen, run_model, run_model_observed};
pub use self::perturb::{Perturbation, Perturber};
pub use self::record::{
    ACTION_DIM, FinalObject, Outcome, PROPRIO_DIM, Recording, SkillOutcome, StepRecord, TakenStart,
    action_vector, from_tool_frame, proprio, proprio_of, to_tool_frame,
};
pub use self::region::RegionStart;
pub use self::runner::{EpisodeSpec, run_expert};
pub(crate) use self::stop::Stop;

/// A seed for episode `index` of `(object, goal)` derived from the run's seed, so that
/// adding objects or goals does not change the other episodes.
pub fn episode_seed(seed: u64, object: &str, goal: skill_api::Corner, index: u64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in object.bytes().chain(goal.name().bytes()) {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    skill_api::prelude::SplitMix::mix(
        seed ^ h ^ index.wrapping_mul(skill_api::prelude::SplitMix::GOLDEN),
    )
}
