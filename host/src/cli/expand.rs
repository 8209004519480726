//! `must expand`: add a skill to a trained model with its backbone frozen, and
//! `must finetune`: refine one skill of it the same way.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use super::PluginArgs;
use crate::eval::progress_bar;
use crate::frozen::FrozenOptions;
use crate::frozen::pipeline::{self, Demos, Mode, Request, Summary};

/// Defaults that reach the expansion targets (docs/experiments.md, "Adding a skill on a frozen backbone").
pub const EXPAND_EPISODES: u64 = 400;
pub const EXPAND_STEPS: u64 = 6000;
pub const FINETUNE_EPISODES: u64 = 100;
pub const FINETUNE_STEPS: u64 = 1000;
/// ProGSS hysteresis of an added skill: its progress output, learnt on the frozen backbone,
/// dips to 0.6–0.8 in the next skill's states, and with the paper's rule ProGSS took the
/// finished skill up again in 11 of 40 center-n-pack episodes (docs/experiments.md, "Adding a skill on a frozen backbone").
pub const EXPAND_HYSTERESIS: f32 = 0.4;

/// The optimiser flags both commands share.
#[derive(Debug, Clone, clap::Args)]
pub struct Optim {
    #[arg(long, value_parser = super::numbers::batch::<i64>, default_value_t = 64)]
    pub batch_size: i64,
    /// Peak learning rate (linear warm-up, then cosine decay to a tenth). Default: 3e-3 for
    /// `expand` (a new head), 3e-4 for `finetune` (refining a trained one).
    #[arg(long, value_parser = super::numbers::learning_rate)]
    pub lr: Option<f64>,
    /// Peak learning rate of the progress output (same schedule). Default: `--lr` (the
    /// shipped expansion). A new output pooling every token of a backbone trained on four
    /// boxes and both goal modes stalled at 3e-3 (L1 0.13) and fits at 5e-4 (0.02):
    /// docs/experiments.md.
    #[arg(long, value_parser = super::numbers::learning_rate, value_name = "LR")]
    pub progress_lr: Option<f64>,
    /// Seed of the demonstrations' episodes, the new weights and the batches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub camera: super::CameraArgs,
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
    #[arg(long, value_parser = super::numbers::episodes::<u64>, default_value_t = EXPAND_EPISODES)]
    pub episodes: u64,
    /// Optimiser steps of the new head and progress output.
    #[arg(long, value_parser = super::numbers::steps, default_value_t = EXPAND_STEPS)]
    pub steps: u64,
    /// Learn from this dataset (made by `must collect` of the task) instead of collecting.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Train the skill afresh even though the model already has it.
    #[arg(long)]
    pub force: bool,
    /// ProGSS hysteresis the new model records for the skill: once a later skill runs, the
    /// skill is taken up again only when its progress falls below θ minus this.
    #[arg(long, value_parser = super::numbers::fraction_f32, default_value_t = EXPAND_HYSTERESIS, value_name = "MARGIN")]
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
    /// The skill to refine: one the model has a head for.
    #[arg(long, value_name = "NAME")]
    pub skill: String,
    /// The new model folder (must not exist).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Collect from this task (default: the skill alone, from its own scene sampler).
    #[arg(long, value_name = "FILE", conflicts_with = "data")]
    pub task: Option<PathBuf>,
    /// Expert episodes to collect.
    #[arg(long, value_parser = super::numbers::episodes::<u64>, default_value_t = FINETUNE_EPISODES, conflicts_with = "data")]
    pub episodes: u64,
    /// Learn from this dataset instead of collecting.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Refine the skill's progress output too (its own, or its row of the shared head).
    #[arg(long)]
    pub with_progress: bool,
    /// Optimiser steps.
    #[arg(long, value_parser = super::numbers::steps, default_value_t = FINETUNE_STEPS)]
    pub steps: u64,
    #[command(flatten)]
    pub optim: Optim,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

/// Peak learning rates: a new head from scratch, and a trained one refined (at 3e-3 a
/// fine-tuned center lost 2 of 40 regression episodes; at 3e-4 it kept within noise).
pub const EXPAND_LR: f64 = 3e-3;
pub const FINETUNE_LR: f64 = 3e-4;

fn options(steps: u64, optim: &Optim, default_lr: f64) -> anyhow::Result<FrozenOptions> {
    let lr = optim.lr.unwrap_or(default_lr);
    let progress_lr = optim.progress_lr.unwrap_or(lr);
    Ok(FrozenOptions {
        steps,
        batch_size: optim.batch_size,
        learning_rate: lr,
        progress_learning_rate: progress_lr,
        seed: optim.seed,
    })
}

fn execute(req: Request, what: &str) -> anyhow::Result<ExitCode> {
    backbone::init_threads();
    let started = Instant::now();
    let bar = progress_bar(1, what);
    let mut stage = String::new();
    let summary: Summary = pipeline::run(&req, |s, done, len| {
        if s != stage {
            stage = s.to_string();
            bar.set_message(format!("{what}: {s}"));
            bar.set_length(len);
        }
        bar.set_position(done);
    })?;
    bar.finish_and_clear();
    let total = started.elapsed().as_secs_f64();
    let tail = &summary.losses[summary.losses.len().saturating_sub(50)..];
    let mean = |f: &dyn Fn(&crate::train::LossPoint) -> f64| {
        tail.iter().map(f).sum::<f64>() / tail.len().max(1) as f64
    };
    let progress = if summary.trained_progress {
        format!("progress L1 {:.4}", mean(&|p| p.progress))
    } else {
        "progress output kept".to_string()
    };
    println!(
        "{what} `{}`: {} samples from {} episodes ({} of the skill); action L1 {:.4}, {progress} (last 50 steps)",
        req.skill,
        summary.samples,
        summary.episodes,
        summary.skill_samples,
        mean(&|p| p.action),
    );
    println!(
        "time {total:.0}s: collection {:.0}s, feature cache {:.1}s, training {:.1}s",
        summary.collect_secs, summary.cache_secs, summary.train_secs
    );
    println!("wrote {}", req.out.display());
    Ok(ExitCode::SUCCESS)
}

pub fn run_expand(args: ExpandArgs) -> anyhow::Result<ExitCode> {
    let registry = args.plugins.load_all()?;
    let demos = match &args.data {
        Some(dir) => Demos::Dataset(dir.clone()),
        None => Demos::Collect {
            episodes: args.episodes,
            seed: args.optim.seed,
        },
    };
    let req = Request {
        model_dir: &args.model,
        skill: &args.skill,
        out: &args.out,
        mode: Mode::Expand { force: args.force },
        task: Some(&args.task),
        demos,
        opts: options(args.steps, &args.optim, EXPAND_LR)?,
        registry: &registry,
        hysteresis: args.hysteresis,
        device: args.optim.device.resolve()?.tch(),
        camera: args.optim.camera.camera_noise,
    };
    execute(req, "expand")
}

pub fn run_finetune(args: FinetuneArgs) -> anyhow::Result<ExitCode> {
    let registry = args.plugins.load_all()?;
    let demos = match &args.data {
        Some(dir) => Demos::Dataset(dir.clone()),
        None => Demos::Collect {
            episodes: args.episodes,
            seed: args.optim.seed,
        },
    };
    let req = Request {
        model_dir: &args.model,
        skill: &args.skill,
        out: &args.out,
        mode: Mode::Finetune {
            with_progress: args.with_progress,
        },
        task: args.task.as_deref(),
        demos,
        opts: options(args.steps, &args.optim, FINETUNE_LR)?,
        registry: &registry,
        hysteresis: 0.0,
        device: args.optim.device.resolve()?.tch(),
        camera: args.optim.camera.camera_noise,
    };
    execute(req, "finetune")
}
