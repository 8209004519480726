//! `must expand`: add a skill to a trained model with its backbone frozen, and
//! `must finetune`: refine one skill of it the same way.

mod args;

use std::process::ExitCode;
use std::time::Instant;

pub use self::args::{ExpandArgs, FinetuneArgs, Optim};
use crate::eval::progress_bar;
use crate::frozen::FrozenOptions;
use crate::frozen::pipeline::{self, Demos, Mode, ProgressRefinement, Request, Summary};
use crate::frozen::recipe::{EXPAND_LR, FINETUNE_LR};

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
    let head = if summary.trained_head {
        ""
    } else {
        "head kept, "
    };
    println!(
        "{what} `{}`: {} samples from {} episodes ({} of the skill); {head}action L1 {:.4}, {progress} (last 50 steps)",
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

/// The demonstrations: the dataset given, or `episodes` expert episodes to collect.
fn demos(data: Option<&std::path::Path>, episodes: u64, optim: &Optim) -> Demos {
    match data {
        Some(dir) => Demos::Dataset(dir.to_path_buf()),
        None => Demos::Collect {
            episodes,
            seed: optim.seed,
        },
    }
}

pub fn run_expand(args: ExpandArgs) -> anyhow::Result<ExitCode> {
    let registry = args.plugins.load_all()?;
    let demos = demos(args.data.as_deref(), args.episodes, &args.optim);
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
    let demos = demos(args.data.as_deref(), args.episodes, &args.optim);
    let req = Request {
        model_dir: &args.model,
        skill: &args.skill,
        out: &args.out,
        mode: Mode::Finetune {
            progress: match (args.with_progress || args.progress_only, args.own_progress) {
                (_, true) => ProgressRefinement::Own,
                (true, false) => ProgressRefinement::Refine,
                (false, false) => ProgressRefinement::Keep,
            },
            keep_head: args.progress_only,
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
