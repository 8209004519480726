//! `must train`: train MuST (or the single-head baseline) on a dataset.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use backbone::{ModelConfig, PolicyKind};
use indicatif::{ProgressBar, ProgressStyle};

use super::PluginArgs;
use crate::dataset::Dataset;
use crate::train::{TrainOptions, load_samples, model_file, train, write_loss_curve};

/// `--help` heading of the options that were measured and did not help: kept so that the
/// trials in docs/experiments.md can be rerun, never part of the shipped recipe.
const EXPERIMENTAL: &str = "Experimental (measured no gain)";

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
    /// `SKILL=W`: give a MuST skill W batches per round of the schedule instead of one
    /// (repeatable). Measured no gain (docs/experiments.md).
    #[arg(long = "skill-weight", value_name = "SKILL=W", help_heading = EXPERIMENTAL)]
    pub skill_weights: Vec<String>,
    /// Ship an exponential moving average of the weights with this decay per step
    /// (0: the last weights). The last raw weights stay in `<DIR>.ckpt/` beside it.
    /// Measured no gain (docs/experiments.md).
    #[arg(long, value_parser = super::numbers::decay, value_name = "DECAY", default_value_t = 0.0, help_heading = EXPERIMENTAL)]
    pub ema: f64,
    /// Weigh a chunk's steps in the action loss by exp(−h/STEPS), so that the first steps,
    /// the ones the closed loop runs, count most (0: every step the same). The shipped
    /// models use 20.
    #[arg(long, value_parser = super::numbers::step_length, value_name = "STEPS", default_value_t = 20.0)]
    pub chunk_decay: f64,
    /// MuST: every batch holds every skill (shared by --skill-weight) and every head is
    /// updated every step, instead of batches that alternate between skills. Measured no
    /// gain (docs/experiments.md).
    #[arg(long, help_heading = EXPERIMENTAL)]
    pub mixed_batches: bool,
    /// Share of training rows that see their goal as the goal image (the packing tote
    /// with the goal corner marked) instead of the instruction, drawn per row and step, so
    /// that one model takes either (`eval --goal-mode`). 0 (the shipped models) builds the
    /// model without the goal-image path and trains on instructions alone;
    /// scripts/train-four-boxes.sh uses 0.5.
    #[arg(long, value_parser = super::numbers::fraction, value_name = "SHARE", default_value_t = 0.0)]
    pub goal_image_rate: f64,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    // Plugins first: isolating one forks a zygote, which must happen before libtorch or
    // this command starts a thread.
    let reg = args.plugins.discover()?;
    let on = args.device.resolve()?;
    let device = on.tch();
    let threads = match args.threads {
        Some(n) => {
            tch::set_num_threads(n);
            n as usize
        }
        None => backbone::init_threads(),
    };
    // A finished model is never replaced, and checkpoints of an earlier run are never
    // pruned into or resumed by accident.
    if args.out.exists() && !args.resume {
        anyhow::bail!(
            "{} already exists; choose another --out or remove it (must train never replaces a model)",
            args.out.display()
        );
    }
    if args.resume && args.out.join(backbone::checkpoint::MODEL_FILE).exists() {
        anyhow::bail!(
            "{} is a finished model; --resume continues a run that was stopped, and must train never replaces a model",
            args.out.display()
        );
    }
    let ckpt = crate::train::checkpoint_root(&args.out);
    if ckpt.exists() && !args.resume {
        anyhow::bail!(
            "{} holds checkpoints of an earlier run; pass --resume to continue it, or remove it",
            ckpt.display()
        );
    }
    let ds = Dataset::open(&args.data)?;
    // The dataset must come from the skills that are loaded now, at the same versions.
    let current: Vec<(String, String)> = ds
        .manifest
        .skills
        .iter()
        .map(|s| {
            (
                s.name.clone(),
                reg.get(&s.name)
                    .map(|p| p.version().to_string())
                    .unwrap_or_else(|| "missing".into()),
            )
        })
        .collect();
    ds.check_skills(&current)?;
    // Every head is built to the model's chunk shape: a skill declaring another cannot be
    // trained in it.
    let out = args.out.display().to_string();
    for p in ds.manifest.skills.iter().filter_map(|s| reg.get(&s.name)) {
        p.check_head_shape(
            [
                ModelConfig::small().chunk_len,
                ModelConfig::small().action_dim,
            ],
            &out,
        )?;
    }
    if let Some(shard) = ds.manifest.shard {
        anyhow::bail!(
            "{}: shard {shard} of a collection, labelled against its own episodes only; join the shards with `must merge` and train on that",
            args.data.display()
        );
    }
    let skill_weights = parse_skill_weights(&args.skill_weights, &ds)?;
    let policy = match args.policy {
        Policy::Must => PolicyKind::Must,
        Policy::SingleHead => PolicyKind::SingleHead,
    };
    // Both shape how batches are shared between MuST's heads; a single head has one, and a
    // flag it would silently ignore must not be recorded in its model.toml as if it applied.
    if policy == PolicyKind::SingleHead {
        if args.mixed_batches {
            anyhow::bail!("--mixed-batches is for --policy must: a single-head model has one head");
        }
        if !args.skill_weights.is_empty() {
            anyhow::bail!("--skill-weight is for --policy must: a single-head model has one head");
        }
    }
    let t0 = Instant::now();
    let samples = load_samples(&ds, &ModelConfig::small())?;
    if samples.is_empty() {
        anyhow::bail!("{}: the dataset has no samples", args.data.display());
    }
    eprintln!(
        "{} samples from {} episodes, loaded in {:.1}s; training on {} with {threads} threads{}",
        samples.len(),
        ds.manifest.episodes.len(),
        t0.elapsed().as_secs_f64(),
        on.name(),
        match crate::train::replicas_on(device, threads) {
            1 => String::new(),
            n => format!(" ({n} data-parallel shares a batch)"),
        }
    );
    let opts = TrainOptions {
        policy,
        steps: args.steps,
        batch_size: args.batch_size,
        learning_rate: args.lr,
        seed: args.seed,
        checkpoint_every: args.checkpoint_every,
        out: args.out.clone(),
        resume: args.resume,
        skill_weights,
        ema: (args.ema > 0.0).then_some(args.ema),
        chunk_decay: (args.chunk_decay > 0.0).then_some(args.chunk_decay),
        mixed_batches: args.mixed_batches,
        goal_image_rate: args.goal_image_rate,
        device,
        replicas: threads,
    };
    let bar = ProgressBar::new(args.steps);
    bar.set_style(
        ProgressStyle::with_template(
            "train [{bar:30}] {pos}/{len} {msg} {elapsed_precise} eta {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let started = Instant::now();
    let mut first = None;
    let (model, losses) = train(&ds, &samples, &opts, |step, p| {
        let first_step = *first.get_or_insert(step);
        let done = (step + 1 - first_step) as f64;
        bar.set_position(step + 1);
        if step % 10 == 0 {
            let rate = done * args.batch_size as f64 / started.elapsed().as_secs_f64();
            bar.set_message(format!(
                "action {:.4} progress {:.4} {rate:.0} samples/s",
                p.action, p.progress
            ));
        }
    })?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    // A resumed run's history holds the steps before it too; its speed is of this run's.
    let ran = losses.len() as u64 - first.map_or(0, |f| f.min(losses.len() as u64));
    let file = model_file(&model, &ds, &samples, &opts, args.steps);
    backbone::save(&model, &file, &args.out)?;
    write_loss_curve(&args.out, &losses)?;
    let tail = &losses[losses.len().saturating_sub(50)..];
    let mean = |f: &dyn Fn(&crate::train::LossPoint) -> f64| {
        tail.iter().map(f).sum::<f64>() / tail.len().max(1) as f64
    };
    println!(
        "trained {} for {} steps in {:.0}s ({:.0} samples/s): action L1 {:.4}, progress L1 {:.4} (last 50 steps)",
        policy.name(),
        losses.len(),
        secs,
        ran as f64 * args.batch_size as f64 / secs,
        mean(&|p| p.action),
        mean(&|p| p.progress)
    );
    println!("wrote {} (loss curve in loss.png)", args.out.display());
    Ok(ExitCode::SUCCESS)
}

/// `--skill-weight SKILL=W` values, checked against the dataset's skills.
fn parse_skill_weights(
    values: &[String],
    ds: &Dataset,
) -> anyhow::Result<std::collections::BTreeMap<String, u32>> {
    let mut weights = std::collections::BTreeMap::new();
    for v in values {
        let parsed = v
            .split_once('=')
            .and_then(|(name, w)| Some((name, w.parse::<u32>().ok().filter(|&w| w >= 1)?)));
        let Some((name, w)) = parsed else {
            anyhow::bail!("--skill-weight {v}: expected SKILL=W with W a whole number ≥ 1");
        };
        if !ds.manifest.skills.iter().any(|s| s.name == name) {
            anyhow::bail!(
                "--skill-weight {v}: {} has no skill `{name}`",
                ds.dir.display()
            );
        }
        weights.insert(name.to_string(), w);
    }
    Ok(weights)
}
