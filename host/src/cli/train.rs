//! `must train`: train MuST (or the single-head baseline) on a dataset.

use std::path::PathBuf;
use std::process::ExitCode;

use backbone::PolicyKind;

use super::PluginArgs;
use crate::train::run::{Request, Trained};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// One head per skill and a progress head (MuST).
    Must,
    /// One head for all steps and no progress head (the paper's Octo baseline).
    SingleHead,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset folder made by `must collect`.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Output model folder; periodic checkpoints go to `<DIR>.ckpt/`.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = Policy::Must)]
    pub policy: Policy,
    /// Optimiser steps (the shipped models: 15 000).
    #[arg(long, value_parser = super::numbers::steps, default_value_t = 15_000)]
    pub steps: u64,
    #[arg(long, value_parser = super::numbers::batch::<i64>, default_value_t = 64)]
    pub batch_size: i64,
    /// Peak learning rate (linear warm-up, then cosine decay to a tenth).
    #[arg(long, value_parser = super::numbers::learning_rate, default_value_t = 3e-3)]
    pub lr: f64,
    /// Seed of the weights and the batches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write a checkpoint every this many steps (0: never).
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: u64,
    /// Threads (default: the machine's cores). On a CPU each step's batch is cut into one
    /// share per thread, each run on its own replica of the model with libtorch on one
    /// thread; the gradients are summed. Results are reproducible for a given seed and
    /// thread count.
    #[arg(long, value_parser = super::numbers::threads)]
    pub threads: Option<i32>,
    /// Continue from the newest complete checkpoint of this run (weights, step, loss
    /// history and Adam's moments: the run goes on as if it had not stopped).
    #[arg(long)]
    pub resume: bool,
    /// Weigh a chunk's steps in the action loss by exp(−h/STEPS), so that the first steps,
    /// the ones the closed loop runs, count most (0: every step the same). The shipped
    /// models use 20.
    #[arg(long, value_parser = super::numbers::step_length, value_name = "STEPS", default_value_t = 20.0)]
    pub chunk_decay: f64,
    /// Share of training rows that see their goal as the goal image (the packing tote
    /// with the goal corner marked) instead of the instruction, drawn per row and step, so
    /// that one model takes either (`eval --goal-mode`). 0 (the shipped models) builds the
    /// model without the goal-image path and trains on instructions alone;
    /// scripts/train-four-boxes.sh uses 0.5.
    #[arg(long, value_parser = super::numbers::fraction, value_name = "SHARE", default_value_t = 0.0)]
    pub goal_image_rate: f64,
    #[cfg(feature = "experiments")]
    #[command(flatten)]
    pub experimental: super::experiments::TrainArgs,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    // Plugins first: isolating one forks a zygote, which must happen before libtorch or
    // this command starts a thread.
    let registry = args.plugins.discover()?;
    #[cfg(feature = "experiments")]
    let experimental = args.experimental.request();
    #[cfg(not(feature = "experiments"))]
    let experimental = crate::train::run::Experimental::default();
    let request = Request {
        device: args.device.resolve()?,
        data: args.data,
        out: args.out,
        policy: match args.policy {
            Policy::Must => PolicyKind::Must,
            Policy::SingleHead => PolicyKind::SingleHead,
        },
        steps: args.steps,
        batch_size: args.batch_size,
        learning_rate: args.lr,
        seed: args.seed,
        checkpoint_every: args.checkpoint_every,
        resume: args.resume,
        threads: args.threads,
        chunk_decay: args.chunk_decay,
        goal_image_rate: args.goal_image_rate,
        experimental,
    };
    let t = crate::train::run::run(&request, &registry)?;
    let Trained {
        action, progress, ..
    } = t;
    // A resumed run's time and speed are of the steps it took, which the line must say.
    let this_run = if t.ran < t.steps {
        format!("the last {} of them in this run, ", t.ran)
    } else {
        String::new()
    };
    println!(
        "trained {} for {} steps ({this_run}{:.0}s, {:.0} samples/s): action L1 {action:.4}, progress L1 {progress:.4} (last 50 steps)",
        t.policy.name(),
        t.steps,
        t.secs,
        t.samples_per_s,
    );
    println!("wrote {} (loss curve in loss.png)", request.out.display());
    Ok(ExitCode::SUCCESS)
}
