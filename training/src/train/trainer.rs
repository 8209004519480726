//! Batch training (paper §IV-C): batches alternate between skills, and each step updates the
//! backbone, that skill's head and the progress head. The single-head baseline trains one
//! head on every step with no progress head. `--resume` continues from the newest complete
//! checkpoint (`checkpoints`).

use std::collections::BTreeMap;
use std::path::PathBuf;

use backbone::checkpoint::{FORMAT, FORMAT_VERSION};
use backbone::{
    HeadEntry, Made, Model, ModelConfig, ModelFile, Observation, Origin, PolicyKind, ProgressEntry,
    ProgressPart, TrainingInfo, fingerprint,
};
use tch::{Device, Tensor};

use super::batches::Batches;
use super::checkpoints::{
    EMA_DIR, Optimisers, checkpoint_root, latest_checkpoint, read_loss_history, save_checkpoint,
};
use super::ema::Ema;
use super::parallel::{DataParallel, shares_of};
use super::samples::Samples;
use crate::dataset::Dataset;

/// How to train.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub policy: PolicyKind,
    pub steps: u64,
    pub batch_size: i64,
    pub learning_rate: f64,
    pub seed: u64,
    pub checkpoint_every: u64,
    pub out: PathBuf,
    pub resume: bool,
    /// MuST batches per round of the schedule, by skill (absent: one).
    pub skill_weights: BTreeMap<String, u32>,
    /// Decay of the weight average the run ships (None: ship the last weights).
    pub ema: Option<f64>,
    /// e-folding length, in steps, of the action loss's weight along a chunk (None: every
    /// step of a chunk weighs the same).
    pub chunk_decay: Option<f64>,
    /// MuST: every batch holds every skill (shares by `skill_weights`) and every head is
    /// updated every step, instead of batches that alternate between skills.
    pub mixed_batches: bool,
    /// Share of rows whose goal is given as the goal image (the instruction then all
    /// `<pad>`) rather than as the instruction (the goal image then blank), drawn per row
    /// and step from the seed. Only a model with the goal-image path reads it.
    pub goal_image_rate: f64,
    /// Where the model trains (`--device`).
    pub device: Device,
    /// Shares each step's batch is cut into on a CPU, each run on its own thread and
    /// model replica (`parallel`); one runs the whole batch on the model. CUDA runs one.
    pub replicas: usize,
    /// Token width and transformer layers of a fresh model (None: `ModelConfig::small`'s).
    pub dim: Option<i64>,
    pub layers: Option<i64>,
}

/// One logged step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossPoint {
    pub step: u64,
    pub action: f64,
    pub progress: f64,
}

/// Learning rate: linear warm-up, then cosine decay to a tenth.
pub fn learning_rate(base: f64, step: u64, steps: u64) -> f64 {
    let warm = 100.min(steps / 10).max(1);
    if step < warm {
        return base * (step + 1) as f64 / warm as f64;
    }
    let t = (step - warm) as f64 / (steps - warm).max(1) as f64;
    base * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * t).cos()))
}

/// `[1, H, 1]` weights of a chunk's steps in the action loss, with mean 1 so the loss keeps
/// its scale: uniform, or falling as `exp(−h/decay)`. Why fall: the closed loop runs only a
/// chunk's first few steps before it looks again, so those are the ones whose precision
/// counts, while later steps are the least certain and take an equal share of the gradient.
pub fn chunk_weights(chunk_len: i64, decay: Option<f64>) -> Tensor {
    let w: Vec<f32> = (0..chunk_len)
        .map(|h| decay.map_or(1.0, |d| (-(h as f64) / d).exp()) as f32)
        .collect();
    let mean = w.iter().sum::<f32>() / w.len().max(1) as f32;
    let w: Vec<f32> = w.iter().map(|x| x / mean).collect();
    Tensor::from_slice(&w).view([1, chunk_len, 1])
}

/// The observation of rows `idx` at `step`. For a model with the goal-image path each row's
/// goal is given one way, drawn from the seed, the step and the row alone (so a step's shares
/// and a resumed run draw the same): as the goal image with the instruction all `<pad>`, or
/// as the instruction with the goal image blank.
pub fn observation(
    samples: &Samples,
    idx: &Tensor,
    device: Device,
    goal: Option<GoalDraw>,
) -> Observation {
    let mut obs = Observation {
        pick: rows_of(&samples.pick, idx, device),
        pack: rows_of(&samples.pack, idx, device),
        proprio: rows_of(&samples.proprio, idx, device),
        goal: rows_of(&samples.goal, idx, device),
        goal_image: None,
    };
    if let Some(draw) = goal {
        let rows = Vec::<i64>::try_from(idx).unwrap_or_default();
        let image: Vec<bool> = rows.iter().map(|&r| draw.is_image(r)).collect();
        let image = Tensor::from_slice(&image).to_device(device);
        let episodes = samples.episode_of.index_select(0, idx);
        let images = rows_of(&samples.goal_images, &episodes, device);
        obs.goal = obs.goal.masked_fill(&image.unsqueeze(1), 0);
        obs.goal_image = Some(images * image.to_kind(tch::Kind::Uint8).view([-1, 1, 1, 1]));
    }
    obs
}

/// Which rows of one step see their goal as the goal image.
#[derive(Clone, Copy, Debug)]
pub struct GoalDraw {
    pub seed: u64,
    pub step: u64,
    pub rate: f64,
}

impl GoalDraw {
    /// Whether sample `row` sees the goal image at this step (the workspace's SplitMix hash
    /// of seed, step and row).
    pub fn is_image(&self, row: i64) -> bool {
        use skill_api::prelude::SplitMix;
        let z = SplitMix::mix(
            self.seed
                .wrapping_mul(SplitMix::GOLDEN)
                .wrapping_add(self.step.wrapping_mul(0xBF58_476D_1CE4_E5B9))
                .wrapping_add(row as u64)
                .wrapping_add(SplitMix::GOLDEN),
        );
        ((z >> 11) as f64 / (1u64 << 53) as f64) < self.rate
    }
}

/// The model file for `model` trained on `ds` so far.
pub fn model_file(
    model: &Model,
    ds: &Dataset,
    samples: &Samples,
    opts: &TrainOptions,
    step: u64,
) -> ModelFile {
    let fp = fingerprint(&model.backbone.vs);
    let origin = Origin {
        made: Made::Trained,
        dataset: ds.dir.display().to_string(),
        task: None,
        steps: opts.steps,
        seed: opts.seed,
        previous: None,
    };
    let heads: BTreeMap<String, HeadEntry> = model
        .heads
        .iter()
        .map(|(name, _)| {
            let version = ds
                .manifest
                .skills
                .iter()
                .find(|s| &s.name == name)
                .map(|s| s.version.clone())
                .unwrap_or_default();
            (
                name.clone(),
                HeadEntry {
                    backbone_fingerprint: fp.clone(),
                    skill_version: version,
                    origin: Some(origin.clone()),
                    reads: None,
                },
            )
        })
        .collect();
    ModelFile {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        policy: model.kind.name().into(),
        skills: model.skills.clone(),
        backbone_fingerprint: fp,
        config: model.config.clone(),
        normalization: samples.normalization.clone(),
        training: TrainingInfo {
            dataset: ds.dir.display().to_string(),
            seed: opts.seed,
            step,
            steps: opts.steps,
            batch_size: opts.batch_size,
            learning_rate: opts.learning_rate,
            skill_weights: opts.skill_weights.clone(),
            ema: opts.ema,
            chunk_decay: opts.chunk_decay,
            mixed_batches: opts.mixed_batches,
            goal_image_rate: model.config.goal_image.then_some(opts.goal_image_rate),
        },
        segment_bounds: samples.segment_bounds.clone(),
        closed_loop: Some(crate::episode::shipped_closed_loop()),
        open_loop: None,
        heads,
        progress: match model.kind {
            PolicyKind::Must => model
                .skills
                .iter()
                .map(|s| {
                    let entry = ProgressEntry {
                        part: ProgressPart::Shared,
                        origin: origin.clone(),
                    };
                    (s.clone(), entry)
                })
                .collect(),
            PolicyKind::SingleHead => BTreeMap::new(),
        },
    }
}

/// Train a model on `samples` of `ds`; `tick(step, point)` is called after every step.
pub fn train(
    ds: &Dataset,
    samples: &Samples,
    opts: &TrainOptions,
    mut tick: impl FnMut(u64, &LossPoint),
) -> anyhow::Result<(Model, Vec<LossPoint>)> {
    let device = opts.device;
    let (mut model, start, resumed_from) = start_or_resume(ds, samples, opts)?;
    // Faster backward passes through the stems; the saved model infers in the default
    // layout (Backbone::set_channels_last).
    model.backbone.module.set_channels_last(true);
    // A checkpoint killed between its weights and its average resumes with the average
    // restarted from the weights: a little worse, never wrong.
    let mut ema = opts.ema.map(|decay| {
        let saved = resumed_from
            .as_ref()
            .and_then(|dir| backbone::load(&dir.join(EMA_DIR), device).ok())
            .map(|(m, _)| m);
        Ema::new(&model, decay, start, saved.as_ref())
    });
    let mut optimisers = Optimisers::new(&model);
    if let Some(dir) = &resumed_from {
        optimisers.resume(dir)?;
    }
    let batches = Batches::new(samples, &model.skills, opts);
    let weights = chunk_weights(model.config.chunk_len, opts.chunk_decay).to_device(device);
    let mut parallel = DataParallel::new(&model, opts.replicas, &weights);
    // A resumed run's loss history starts with the steps before its checkpoint, so that
    // its `loss.csv` is the whole run's.
    let mut losses = match &resumed_from {
        Some(dir) => read_loss_history(dir, start)?,
        None => Vec::new(),
    };
    // Fault injection for the tests: die as a kill would, after this many steps, so that a
    // killed run is reproduced exactly rather than raced against.
    let abort_after: Option<u64> = std::env::var("MUST_FAULT_ABORT_AFTER_STEP")
        .ok()
        .and_then(|v| v.parse().ok());

    for step in start..opts.steps {
        let lr = learning_rate(opts.learning_rate, step, opts.steps);
        let batch = batches.at(step);
        let goal_draw = model.config.goal_image.then_some(GoalDraw {
            seed: opts.seed,
            step,
            rate: opts.goal_image_rate,
        });
        let shares = shares_of(&batch.parts, parallel.replicas(), |idx| {
            let labels = model
                .progress
                .as_ref()
                .map(|_| rows_of(&samples.progress, idx, device));
            (
                observation(samples, idx, device, goal_draw),
                rows_of(batch.chunks, idx, device),
                labels,
            )
        });
        optimisers.zero_grad(&batch.parts);
        let (action, progress) = parallel.backward(&model, shares)?;
        optimisers.step(&batch.parts, lr);
        parallel.sync();
        let point = LossPoint {
            step,
            action,
            progress,
        };
        // A non-finite loss has already poisoned the weights it updated: stop, and leave
        // the last checkpoint as it was.
        if !(point.action.is_finite() && point.progress.is_finite()) {
            return Err(crate::exit::RuntimeFailure(format!(
                "training diverged at step {step} (action loss {}, progress loss {}); the \
                 newest checkpoint in {} is from before it",
                point.action,
                point.progress,
                checkpoint_root(&opts.out).display()
            ))
            .into());
        }
        if let Some(e) = ema.as_mut() {
            e.update();
        }
        losses.push(point);
        tick(step, &point);
        let done = step + 1;
        // With an average, the last raw weights are kept as a checkpoint too: the output
        // folder gets the average.
        let last = done == opts.steps && ema.is_some();
        if opts.checkpoint_every > 0
            && ((done % opts.checkpoint_every == 0 && done < opts.steps) || last)
        {
            save_checkpoint(
                &model,
                ema.as_mut(),
                &optimisers,
                ds,
                samples,
                opts,
                done,
                &losses,
            )?;
        }
        if abort_after == Some(done) {
            // No unwinding, no destructors: what is on disk is what a kill leaves.
            std::process::exit(137);
        }
    }
    if let Some(e) = ema.as_mut() {
        e.swap();
    }
    Ok((model, losses))
}

/// A fresh model, or with `--resume` the newest checkpoint of this run: its step, and its
/// folder. A checkpoint of a run with other options (an earlier run into the same `--out`)
/// is refused, naming what differs, rather than resumed as if it were this one.
fn start_or_resume(
    ds: &Dataset,
    samples: &Samples,
    opts: &TrainOptions,
) -> anyhow::Result<(Model, u64, Option<PathBuf>)> {
    let skills: Vec<String> = ds.manifest.skills.iter().map(|s| s.name.clone()).collect();
    tch::manual_seed(opts.seed as i64);
    // The goal-image path only where some rows are given goal images: at rate 0 the model
    // is the instruction-only one the shipped models are.
    let small = ModelConfig::small();
    let config = ModelConfig {
        goal_image: opts.goal_image_rate > 0.0,
        dim: opts.dim.unwrap_or(small.dim),
        layers: opts.layers.unwrap_or(small.layers),
        ..small
    };
    let fresh = Model::new(config, opts.policy, skills, opts.device);
    let Some(dir) = latest_checkpoint(&opts.out).filter(|_| opts.resume) else {
        return Ok((fresh, 0, None));
    };
    let (m, file) = backbone::load(&dir, opts.device)?;
    if m.kind != opts.policy {
        anyhow::bail!(
            "{}: a {} checkpoint cannot resume a {} run",
            dir.display(),
            m.kind.name(),
            opts.policy.name()
        );
    }
    if (m.config.dim, m.config.layers) != (fresh.config.dim, fresh.config.layers) {
        anyhow::bail!(
            "{}: this checkpoint is of a model with dim {} and {} layers, this run's has dim {} and {}; resume with that run's options",
            dir.display(),
            m.config.dim,
            m.config.layers,
            fresh.config.dim,
            fresh.config.layers
        );
    }
    let mut want = model_file(&m, ds, samples, opts, file.training.step).training;
    // The raw weights of an averaging run record no average (see save_checkpoint).
    want.ema = file.training.ema;
    if let Some((option, value)) = differing_option(&file.training, &want) {
        anyhow::bail!(
            "{}: this checkpoint is of a run with another {option} ({value}); remove {} to start afresh, or resume with that run's options",
            dir.display(),
            checkpoint_root(&opts.out).display()
        );
    }
    eprintln!(
        "resuming from {} (step {})",
        dir.display(),
        file.training.step
    );
    Ok((m, file.training.step, Some(dir)))
}

/// The first recorded training option (other than the step reached) in which two runs
/// differ: its name and its value in `a`.
fn differing_option(a: &TrainingInfo, b: &TrainingInfo) -> Option<(&'static str, String)> {
    let options = |t: &TrainingInfo| {
        [
            ("dataset", t.dataset.clone()),
            ("seed", t.seed.to_string()),
            ("steps", t.steps.to_string()),
            ("batch size", t.batch_size.to_string()),
            ("learning rate", t.learning_rate.to_string()),
            ("skill weights", format!("{:?}", t.skill_weights)),
            ("chunk decay", format!("{:?}", t.chunk_decay)),
            ("batch mixing", t.mixed_batches.to_string()),
            ("goal image rate", format!("{:?}", t.goal_image_rate)),
        ]
    };
    options(a)
        .into_iter()
        .zip(options(b))
        .find(|((_, x), (_, y))| x != y)
        .map(|(first, _)| first)
}

/// The rows `idx` of `t`, on `device`.
fn rows_of(t: &Tensor, idx: &Tensor, device: Device) -> Tensor {
    t.index_select(0, idx).to_device(device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn goal_draws_repeat_and_give_the_rate() {
        let draw = |rate, step| GoalDraw {
            seed: 3,
            step,
            rate,
        };
        let rows = 0..4000i64;
        let share = rows.clone().filter(|&r| draw(0.5, 7).is_image(r)).count() as f64 / 4000.0;
        assert!((share - 0.5).abs() < 0.03, "{share}");
        assert!(rows.clone().all(|r| !draw(0.0, 7).is_image(r)));
        assert!(rows.clone().all(|r| draw(1.0, 7).is_image(r)));
        // The same row, step and seed draw the same; another step draws afresh.
        assert!(
            rows.clone()
                .all(|r| draw(0.5, 7).is_image(r) == draw(0.5, 7).is_image(r))
        );
        assert!(
            rows.clone()
                .any(|r| draw(0.5, 7).is_image(r) != draw(0.5, 8).is_image(r))
        );
    }

    #[test]
    fn chunk_weights_keep_the_loss_scale_and_fall_along_the_chunk() {
        let flat: Vec<f32> = chunk_weights(4, None).flatten(0, -1).try_into().unwrap();
        assert_eq!(flat, [1.0; 4]);
        let w: Vec<f32> = chunk_weights(50, Some(10.0))
            .flatten(0, -1)
            .try_into()
            .unwrap();
        assert!((w.iter().sum::<f32>() / 50.0 - 1.0).abs() < 1e-5);
        assert!(w.windows(2).all(|p| p[1] < p[0]));
        assert!((w[10] / w[0] - (-1.0f32).exp()).abs() < 1e-5);
    }
}
