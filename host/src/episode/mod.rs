//! Episodes in the cell: running the experts through a task, and what gets recorded.

mod ensemble;
mod model_runner;
mod perturb;
mod record;
mod redo;
mod runner;
mod score;

pub use self::ensemble::ChunkBuffer;
pub use self::model_runner::{Inference, ModelPolicy, Seen, run_model, run_model_observed};
pub use self::perturb::{Perturbation, Perturber};
pub use self::record::{
    ACTION_DIM, FinalObject, Outcome, PROPRIO_DIM, Recording, SkillOutcome, StepRecord,
    action_vector, from_tool_frame, proprio, to_tool_frame,
};
pub use self::runner::{EpisodeSpec, run_expert};
