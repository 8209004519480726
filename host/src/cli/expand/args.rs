//! The flags of `must expand` and `must finetune`.

use std::path::PathBuf;

use crate::cli::{CameraArgs, DeviceArgs, PluginArgs, numbers};
use crate::frozen::recipe::{
    EXPAND_EPISODES, EXPAND_HYSTERESIS, EXPAND_STEPS, FINETUNE_EPISODES, FINETUNE_STEPS,
};

/// The optimiser flags both commands share.
#[derive(Debug, Clone, clap::Args)]
pub struct Optim {
    #[arg(long, value_parser = numbers::batch::<i64>, default_value_t = 64)]
    pub batch_size: i64,
    /// Peak learning rate (linear warm-up, then cosine decay to a tenth). Default: 3e-3 for
    /// `expand` (a new head), 3e-4 for `finetune` (refining a trained one).
    #[arg(long, value_parser = numbers::learning_rate)]
    pub lr: Option<f64>,
    /// Peak learning rate of the progress output (same schedule). Default: `--lr` (the
    /// shipped expansion).
    #[arg(long, value_parser = numbers::learning_rate, value_name = "LR")]
    pub progress_lr: Option<f64>,
    /// Seed of the demonstrations' episodes, the new weights and the batches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub device: DeviceArgs,
    #[command(flatten)]
    pub camera: CameraArgs,
}

#[derive(Debug, clap::Args)]
pub struct ExpandArgs {
    /// The trained model to expand (only read).
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// The skill to add: a discovered plugin that has no head in the model.
    #[arg(long, value_name = "NAME")]
    pub skill: String,
    /// A task whose sequence holds the skill; its other skills must be trained in the model.
    #[arg(long, value_name = "FILE")]
    pub task: PathBuf,
    /// The new model folder (must not exist).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Expert episodes of the task to learn from.
    #[arg(long, value_parser = numbers::episodes::<u64>, default_value_t = EXPAND_EPISODES)]
    pub episodes: u64,
    /// Optimiser steps of the new head and progress output.
    #[arg(long, value_parser = numbers::steps, default_value_t = EXPAND_STEPS)]
    pub steps: u64,
    /// Learn from this dataset (made by `must collect` of the task) instead of collecting.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Train the skill afresh even though the model already has it.
    #[arg(long)]
    pub force: bool,
    /// ProGSS hysteresis the new model records for the skill: once a later skill runs, the
    /// skill is taken up again only when its progress falls below θ minus this.
    #[arg(long, value_parser = numbers::fraction_f32, default_value_t = EXPAND_HYSTERESIS, value_name = "MARGIN")]
    pub hysteresis: f32,
    #[command(flatten)]
    pub optim: Optim,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

#[derive(Debug, clap::Args)]
pub struct FinetuneArgs {
    /// The trained model (only read).
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// The skill to refine: one the model has a head for (`all` for a single-head model:
    /// its one head, on every skill's steps of --task or --data).
    #[arg(long, value_name = "NAME")]
    pub skill: String,
    /// The new model folder (must not exist).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Collect from this task (default: the skill alone, from its own scene sampler).
    #[arg(long, value_name = "FILE", conflicts_with = "data")]
    pub task: Option<PathBuf>,
    /// Expert episodes to collect.
    #[arg(long, value_parser = numbers::episodes::<u64>, default_value_t = FINETUNE_EPISODES, conflicts_with = "data")]
    pub episodes: u64,
    /// Learn from this dataset instead of collecting.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Refine the skill's progress output too (its own, or its row of the shared head).
    #[arg(long)]
    pub with_progress: bool,
    /// Give the skill a progress output of its own, learnt afresh over every output token of
    /// the frozen backbone (as an added skill's), and read in place of its row of the shared
    /// head from then on: for a skill whose done and not-done states the shared head's one
    /// row cannot tell apart. The row itself is kept as it was.
    #[arg(long, conflicts_with = "with_progress")]
    pub own_progress: bool,
    /// Refine the skill's progress output alone (as --with-progress, or the fresh output of
    /// --own-progress), its head kept bit for bit: for a skill whose actions hold and whose
    /// progress misreads a state (the shipped pick after a drop).
    #[arg(long)]
    pub progress_only: bool,
    /// Optimiser steps.
    #[arg(long, value_parser = numbers::steps, default_value_t = FINETUNE_STEPS)]
    pub steps: u64,
    #[command(flatten)]
    pub optim: Optim,
    #[command(flatten)]
    pub plugins: PluginArgs,
}
