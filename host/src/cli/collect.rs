//! `must collect`: expert demonstrations of a task, recorded into a dataset.

use std::path::PathBuf;
use std::process::ExitCode;

use super::PluginArgs;
use crate::cell::Catalogue;
use crate::dataset::{CollectPlan, collect};
use crate::episode::Perturbation;
use crate::eval::progress_bar;
use crate::task::Task;
use crate::task::resolve_objects;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task file (TOML), e.g. tasks/pick-n-pack.toml.
    #[arg(long, value_name = "FILE")]
    pub task: PathBuf,
    /// Episodes to run; they cycle through the objects, then the goals. Only episodes the
    /// experts complete are kept.
    #[arg(long, value_parser = super::numbers::episodes::<u64>)]
    pub episodes: u64,
    /// Seed of the run; each episode's seed is derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Comma-separated object names (default: the task's objects).
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub objects: Vec<String>,
    /// Record camera images every this many steps.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..))]
    pub obs_stride: u64,
    /// Perturb the experts DART-style: excursions off their path started per 100 steps on
    /// average (0: clean demonstrations). Chunks that contain a perturbed step are never
    /// trained on; the experts' recoveries are. The shipped models' data uses the default.
    #[arg(long, value_parser = super::numbers::perturb_rate, default_value_t = 0.6, value_name = "RATE")]
    pub perturb: f32,
    /// Largest excursion offset along each axis, metres.
    #[arg(long, value_parser = super::numbers::perturb_offset, default_value_t = 0.03, value_name = "METRES")]
    pub perturb_offset: f32,
    /// Besides each episode, record it again disturbed (comma-separated kinds, as `eval
    /// --disturb`) from the disturbance on: the experts taking the task up again from where
    /// the world left it, an episode of its own in the dataset. A kind named twice is drawn
    /// twice as often.
    #[arg(long, value_enum, value_delimiter = ',', value_name = "KINDS")]
    pub disturb: Vec<crate::episode::DisturbKind>,
    /// Chance that an episode's disturbed run is recorded too.
    #[arg(long, value_parser = super::numbers::fraction_f32, default_value_t = 1.0, value_name = "RATE")]
    pub disturb_rate: f32,
    /// Chance (0–1) that a kept episode is followed by a world change: the object is knocked
    /// a few centimetres off the goal and out of square, and the last skill's expert redoes
    /// it from where the episode left the tool, recorded as an episode of its own. The
    /// open-loop models learn their redo from these (scripts/open-loop.sh uses 0.5); the
    /// closed-loop models measured no gain from them (docs/experiments.md).
    #[arg(value_parser = super::numbers::fraction_f32, long, default_value_t = 0.0, value_name = "CHANCE")]
    pub redo: f32,
    /// Output dataset folder (must not exist yet).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Record only part I of N (from 0) of the run's episodes; `must merge` joins the parts
    /// into the dataset the whole run writes.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::shard::Shard>,
    #[command(flatten)]
    pub camera: super::CameraArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let catalogue = Catalogue::builtin();
    let task = Task::load(&args.task, &catalogue)?;
    let objects = resolve_objects(&args.objects, &task, &catalogue)?;
    let (_reg, sequence) = args.plugins.load_for_task(&task)?;
    let sequence: Vec<&_> = sequence.iter().collect();
    let shard = args.shard.unwrap_or(crate::shard::Shard::WHOLE);
    let disturbances =
        crate::episode::Disturbances::of_flags(&args.disturb, args.disturb_rate, &sequence, &task)?;
    if args.redo > 0.0 && !task.starts.is_empty() {
        anyhow::bail!(
            "--redo {}: the task in {} is demonstrated in several sequences (`starts`); redos are recorded for a task of one sequence",
            args.redo,
            task.path.display()
        );
    }
    let bar = progress_bar(shard.range(args.episodes as usize).len() as u64, "collect");
    let done = collect(
        &sequence,
        &task,
        &objects,
        CollectPlan {
            episodes: args.episodes,
            seed: args.seed,
            obs_stride: args.obs_stride,
            perturbation: Perturbation {
                rate: args.perturb,
                max_offset: args.perturb_offset,
            },
            redo: args.redo,
            disturbances,
            shard,
            camera: args.camera.camera_noise,
        },
        &args.out,
        || bar.inc(1),
    )?;
    bar.finish_and_clear();
    print!(
        "{}",
        done.summary(shard.range(args.episodes as usize).len(), shard, &args.out)
    );
    Ok(ExitCode::SUCCESS)
}
