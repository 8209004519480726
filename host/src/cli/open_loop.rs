//! `must open-loop`: a copy of a trained model whose heads give each skill's whole
//! trajectory from one look, its backbone and progress head frozen (`eval` then runs it
//! open loop: one look a skill).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use crate::cli::{DeviceArgs, numbers};
use crate::eval::progress_bar;
use crate::frozen::FrozenOptions;
use crate::frozen::open_loop::{self, OPEN_LOOP_LR, OPEN_LOOP_STEPS, Request};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The trained closed-loop model (only read).
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Demonstrations (made by `must collect`); each head learns from the first that holds
    /// its skill. Repeat it for skills demonstrated in different tasks.
    #[arg(long, value_name = "DIR", required = true)]
    pub data: Vec<PathBuf>,
    /// The new model folder (must not exist).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Optimiser steps per head.
    #[arg(long, value_parser = numbers::steps, default_value_t = OPEN_LOOP_STEPS)]
    pub steps: u64,
    #[arg(long, value_parser = numbers::batch::<i64>, default_value_t = 64)]
    pub batch_size: i64,
    /// Peak learning rate (linear warm-up, then cosine decay to a tenth).
    #[arg(long, value_parser = numbers::learning_rate, default_value_t = OPEN_LOOP_LR)]
    pub lr: f64,
    /// Seed of the weights' batches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub device: DeviceArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    backbone::init_threads();
    let started = Instant::now();
    let req = Request {
        model_dir: &args.model,
        data: &args.data,
        out: &args.out,
        opts: FrozenOptions {
            steps: args.steps,
            batch_size: args.batch_size,
            learning_rate: args.lr,
            progress_learning_rate: args.lr,
            seed: args.seed,
        },
        device: args.device.resolve()?.tch(),
    };
    let bar = progress_bar(1, "open-loop");
    let mut stage = String::new();
    let summary = open_loop::run(&req, |s, done, len| {
        if s != stage {
            stage = s.to_string();
            bar.set_message(format!("open-loop: {s}"));
            bar.set_length(len);
        }
        bar.set_position(done);
    })?;
    bar.finish_and_clear();
    for h in &summary.heads {
        println!(
            "head `{}`: {} samples of {}; action L1 {:.4} → {:.4} (first and last 50 steps)",
            h.head,
            h.samples,
            h.dataset.display(),
            h.first_loss,
            h.last_loss
        );
    }
    println!(
        "time {:.0}s: samples {:.0}s, feature cache {:.0}s, training {:.0}s",
        started.elapsed().as_secs_f64(),
        summary.load_secs,
        summary.cache_secs,
        summary.train_secs
    );
    println!("wrote {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}
