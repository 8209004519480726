//! One `must train` run: the dataset checked against the skills loaded now, its samples
//! loaded, the model trained (or its stopped run resumed) and written with its loss curve.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use backbone::{ModelConfig, PolicyKind};
use indicatif::{ProgressBar, ProgressStyle};

use super::{LossPoint, TrainOptions, load_samples, model_file, train, write_loss_curve};
use crate::dataset::Dataset;
use crate::device::Device;
use crate::plugins::Registry;

/// What one `train` run trains, on what, and where it writes.
pub struct Request {
    /// Dataset folder made by `must collect`.
    pub data: PathBuf,
    /// The model folder to write (checkpoints go to `<out>.ckpt/`).
    pub out: PathBuf,
    pub policy: PolicyKind,
    pub steps: u64,
    pub batch_size: i64,
    /// Peak learning rate.
    pub learning_rate: f64,
    pub seed: u64,
    /// Steps between checkpoints (0: none).
    pub checkpoint_every: u64,
    /// Continue the stopped run `out`'s checkpoints hold.
    pub resume: bool,
    /// libtorch's threads (`None`: the machine's cores).
    pub threads: Option<i32>,
    /// Decay of a chunk step's weight in the action loss, in steps (0: none).
    pub chunk_decay: f64,
    /// Share of rows that see the goal image instead of the instruction.
    pub goal_image_rate: f64,
    pub device: Device,
    pub experimental: Experimental,
}

/// The training options that measured no gain (docs/experiments.md), kept so that those
/// trials can be rerun: none of them is part of the shipped recipe.
#[derive(Default)]
pub struct Experimental {
    /// `SKILL=W`: W batches per round of the schedule for that skill.
    pub skill_weights: Vec<String>,
    /// Decay of the weight average shipped (0: the last weights).
    pub ema: f64,
    /// Every batch holds every skill, instead of batches that alternate between skills.
    pub mixed_batches: bool,
    /// A fresh model's token width and transformer layers instead of the small model's.
    pub dim: Option<i64>,
    pub layers: Option<i64>,
}

/// A finished run, for the terminal.
pub struct Trained {
    pub policy: PolicyKind,
    /// Steps in the loss history (a resumed run's include those before it).
    pub steps: usize,
    /// Steps this run took (fewer than `steps` when it resumed a checkpoint).
    pub ran: usize,
    /// Of this run's steps.
    pub secs: f64,
    /// Of this run's steps.
    pub samples_per_s: f64,
    /// Mean L1 losses of the last 50 steps.
    pub action: f64,
    pub progress: f64,
}

/// Run `r` with the plugins of `registry` (discovered before any thread started).
pub fn run(r: &Request, registry: &Registry) -> anyhow::Result<Trained> {
    let threads = match r.threads {
        Some(n) => {
            tch::set_num_threads(n);
            n as usize
        }
        None => backbone::init_threads(),
    };
    refuse_to_replace(r)?;
    let ds = open_dataset(r, registry)?;
    let opts = options(r, &ds, threads)?;
    let t0 = Instant::now();
    let samples = load_samples(&ds, &ModelConfig::small())?;
    if samples.is_empty() {
        anyhow::bail!("{}: the dataset has no samples", r.data.display());
    }
    eprintln!(
        "{} samples from {} episodes, loaded in {:.1}s; training on {} with {threads} threads{}",
        samples.len(),
        ds.manifest.episodes.len(),
        t0.elapsed().as_secs_f64(),
        r.device.name(),
        match super::replicas_on(opts.device, threads) {
            1 => String::new(),
            n => format!(" ({n} data-parallel shares a batch)"),
        }
    );
    let bar = ProgressBar::new(r.steps);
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
            let rate = done * r.batch_size as f64 / started.elapsed().as_secs_f64();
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
    let file = model_file(&model, &ds, &samples, &opts, r.steps);
    // The loss curve goes in with the model: a kill between the two leaves neither.
    backbone::save_with(&model, &file, &r.out, |tmp| write_loss_curve(tmp, &losses))?;
    let tail = &losses[losses.len().saturating_sub(50)..];
    let mean =
        |f: &dyn Fn(&LossPoint) -> f64| tail.iter().map(f).sum::<f64>() / tail.len().max(1) as f64;
    Ok(Trained {
        policy: r.policy,
        steps: losses.len(),
        ran: ran as usize,
        secs,
        samples_per_s: ran as f64 * r.batch_size as f64 / secs,
        action: mean(&|p| p.action),
        progress: mean(&|p| p.progress),
    })
}

/// A finished model is never replaced, and checkpoints of an earlier run are never
/// pruned into or resumed by accident.
fn refuse_to_replace(r: &Request) -> anyhow::Result<()> {
    if r.out.exists() && !r.resume {
        anyhow::bail!(
            "{} already exists; choose another --out or remove it (must train never replaces a model)",
            r.out.display()
        );
    }
    if r.resume && r.out.join(backbone::checkpoint::MODEL_FILE).exists() {
        anyhow::bail!(
            "{} is a finished model; --resume continues a run that was stopped, and must train never replaces a model",
            r.out.display()
        );
    }
    let ckpt = super::checkpoint_root(&r.out);
    if ckpt.exists() && !r.resume {
        anyhow::bail!(
            "{} holds checkpoints of an earlier run; pass --resume to continue it, or remove it",
            ckpt.display()
        );
    }
    Ok(())
}

/// The dataset of `r`, checked against the skills of `registry`: made by the same versions,
/// each to the model's chunk shape, and whole (not one shard).
fn open_dataset(r: &Request, registry: &Registry) -> anyhow::Result<Dataset> {
    let ds = Dataset::open(&r.data)?;
    let current: Vec<(String, String)> = ds
        .manifest
        .skills
        .iter()
        .map(|s| {
            let version = registry.get(&s.name).map(|p| p.version().to_string());
            (s.name.clone(), version.unwrap_or_else(|| "missing".into()))
        })
        .collect();
    ds.check_skills(&current)?;
    // Every head is built to the model's chunk shape: a skill declaring another cannot be
    // trained in it.
    let out = r.out.display().to_string();
    let shape = [
        ModelConfig::small().chunk_len,
        ModelConfig::small().action_dim,
    ];
    for p in ds
        .manifest
        .skills
        .iter()
        .filter_map(|s| registry.get(&s.name))
    {
        p.check_head_shape(shape, &out)?;
    }
    if let Some(shard) = ds.manifest.shard {
        anyhow::bail!(
            "{}: shard {shard} of a collection, labelled against its own episodes only; join the shards with `must merge` and train on that",
            r.data.display()
        );
    }
    Ok(ds)
}

/// The trainer's options for `r` on `ds`, with `threads` replicas on a CPU.
fn options(r: &Request, ds: &Dataset, threads: usize) -> anyhow::Result<TrainOptions> {
    let x = &r.experimental;
    // Both shape how batches are shared between MuST's heads; a single head has one, and a
    // flag it would silently ignore must not be recorded in its model.toml as if it applied.
    if r.policy == PolicyKind::SingleHead {
        if x.mixed_batches {
            anyhow::bail!("--mixed-batches is for --policy must: a single-head model has one head");
        }
        if !x.skill_weights.is_empty() {
            anyhow::bail!("--skill-weight is for --policy must: a single-head model has one head");
        }
    }
    // `--dim`'s and `--layers`' ranges are clap's (`numbers`); the heads are the model's.
    if let Some(dim) = x.dim {
        let heads = ModelConfig::small().heads;
        if dim < heads || dim % heads != 0 {
            anyhow::bail!(
                "--dim {dim}: the token width must be a positive multiple of the {heads} attention heads"
            );
        }
    }
    Ok(TrainOptions {
        policy: r.policy,
        steps: r.steps,
        batch_size: r.batch_size,
        learning_rate: r.learning_rate,
        seed: r.seed,
        checkpoint_every: r.checkpoint_every,
        out: r.out.clone(),
        resume: r.resume,
        skill_weights: parse_skill_weights(&x.skill_weights, ds)?,
        ema: (x.ema > 0.0).then_some(x.ema),
        chunk_decay: (r.chunk_decay > 0.0).then_some(r.chunk_decay),
        mixed_batches: x.mixed_batches,
        goal_image_rate: r.goal_image_rate,
        device: r.device.tch(),
        replicas: threads,
        dim: x.dim,
        layers: x.layers,
    })
}

/// `--skill-weight SKILL=W` values, checked against the dataset's skills.
fn parse_skill_weights(values: &[String], ds: &Dataset) -> anyhow::Result<BTreeMap<String, u32>> {
    let mut weights = BTreeMap::new();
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
