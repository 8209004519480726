//! A run's checkpoints, `<out>.ckpt/step-N`: the raw weights (and the weight average in
//! `ema/`), with the loss history and Adam's moments beside each, so that `--resume`
//! continues the uninterrupted run bit for bit. Each is written whole or not at all, the
//! history and the moments before the checkpoint that resumes with them; the newest two
//! are kept.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use backbone::Model;
use tch::Tensor;

use super::adam::Adam;
use super::ema::Ema;
use super::samples::Samples;
use super::trainer::{LossPoint, TrainOptions, model_file};
use crate::dataset::Dataset;

/// Where a checkpoint keeps the weight average, beside the raw weights it resumes from.
pub const EMA_DIR: &str = "ema";

/// Where periodic checkpoints of a run into `out` go: `<out>.ckpt/step-NNNNNNN`.
pub fn checkpoint_root(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    out.with_file_name(format!("{name}.ckpt"))
}

/// The newest complete checkpoint of a run, if any.
pub fn latest_checkpoint(out: &Path) -> Option<PathBuf> {
    let mut steps: Vec<PathBuf> = std::fs::read_dir(checkpoint_root(out))
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("step-"))
        })
        .filter(|p| p.join(backbone::checkpoint::MODEL_FILE).exists())
        .collect();
    steps.sort();
    steps.pop()
}

/// `<out>.ckpt/step-N`: the raw weights, and the average in its `ema/` folder.
#[allow(clippy::too_many_arguments)]
pub(super) fn save_checkpoint(
    model: &Model,
    ema: Option<&mut Ema>,
    optimisers: &Optimisers,
    ds: &Dataset,
    samples: &Samples,
    opts: &TrainOptions,
    done: u64,
    losses: &[LossPoint],
) -> anyhow::Result<()> {
    let dir = checkpoint_root(&opts.out).join(format!("step-{done:07}"));
    // The loss history first (whole or not at all), then the checkpoint that resumes
    // with it: a checkpoint never lacks its history.
    crate::fsutil::create_dir(&checkpoint_root(&opts.out))?;
    crate::fsutil::write_atomic(&loss_history_path(&dir), super::loss_csv(losses).as_bytes())?;
    optimisers.save(&optimiser_state_path(&dir))?;
    // The raw weights are no average, whatever the run ships.
    let mut raw = model_file(model, ds, samples, opts, done);
    raw.training.ema = None;
    backbone::save(model, &raw, &dir)?;
    if let Some(e) = ema {
        e.swap();
        let saved = backbone::save(
            model,
            &model_file(model, ds, samples, opts, done),
            &dir.join(EMA_DIR),
        );
        e.swap();
        saved?;
    }
    prune_checkpoints(&opts.out, 2);
    Ok(())
}

/// Where the loss history of the checkpoint `dir` is kept: `loss-step-N.csv` beside it.
fn loss_history_path(dir: &Path) -> PathBuf {
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    dir.with_file_name(format!("loss-{name}.csv"))
}

/// Where the optimisers' state of the checkpoint `dir` is kept: `adam-step-N.safetensors`
/// beside it, written before it (as its loss history is).
fn optimiser_state_path(dir: &Path) -> PathBuf {
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    dir.with_file_name(format!("adam-{name}.safetensors"))
}

/// The Adam of each part of a model being trained: the backbone's and the progress head's
/// step every step, a head's on the steps whose batch trains it.
pub(super) struct Optimisers {
    /// `(part name, its optimiser)`: the backbone, the progress head, then the heads.
    backbone: (String, Adam),
    progress: Option<(String, Adam)>,
    heads: Vec<(String, Adam)>,
}

impl Optimisers {
    pub(super) fn new(model: &Model) -> Optimisers {
        Optimisers {
            backbone: ("backbone".into(), Adam::new(&model.backbone.vs)),
            progress: model
                .progress
                .as_ref()
                .map(|p| ("progress".into(), Adam::new(&p.vs))),
            heads: model
                .heads
                .iter()
                .map(|(n, h)| (format!("heads/{n}"), Adam::new(&h.vs)))
                .collect(),
        }
    }

    /// The parts a step with these runs of rows trains.
    fn stepped<'a>(
        &'a mut self,
        parts: &[(usize, Vec<i64>)],
    ) -> impl Iterator<Item = &'a mut Adam> + 'a {
        let mut heads: Vec<bool> = vec![false; self.heads.len()];
        for (head, _) in parts {
            heads[*head] = true;
        }
        std::iter::once(&mut self.backbone.1)
            .chain(self.progress.as_mut().map(|(_, o)| o))
            .chain(
                self.heads
                    .iter_mut()
                    .zip(heads)
                    .filter(|(_, trained)| *trained)
                    .map(|((_, o), _)| o),
            )
    }

    pub(super) fn zero_grad(&mut self, parts: &[(usize, Vec<i64>)]) {
        self.stepped(parts).for_each(Adam::zero_grad);
    }

    pub(super) fn step(&mut self, parts: &[(usize, Vec<i64>)], lr: f64) {
        self.stepped(parts).for_each(|o| o.step(lr));
    }

    fn all(&self) -> impl Iterator<Item = &(String, Adam)> {
        std::iter::once(&self.backbone)
            .chain(self.progress.as_ref())
            .chain(&self.heads)
    }

    /// Write every part's moments to `path`, whole or not at all.
    fn save(&self, path: &Path) -> anyhow::Result<()> {
        let named: Vec<(String, Tensor)> = self
            .all()
            .flat_map(|(part, o)| o.state(&format!("{part}:")))
            .collect();
        crate::fsutil::write_atomic_with(path, |tmp| {
            Tensor::write_safetensors(&named, tmp)
                .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
        })
    }

    /// Take up the moments saved with the checkpoint `dir`. A checkpoint from before they
    /// were saved resumes with fresh moments, as such checkpoints always did, with a warning.
    pub(super) fn resume(&mut self, dir: &Path) -> anyhow::Result<()> {
        let path = optimiser_state_path(dir);
        if !path.exists() {
            eprintln!(
                "warning: {} has no optimiser state ({}); Adam's moments restart from zero, so \
                 the run will not be the uninterrupted one's",
                dir.display(),
                path.display()
            );
            return Ok(());
        }
        let saved: HashMap<String, Tensor> = Tensor::read_safetensors(&path)
            .map_err(|e| {
                anyhow::anyhow!("{}: not a readable optimiser state ({e})", path.display())
            })?
            .into_iter()
            .collect();
        let Optimisers {
            backbone,
            progress,
            heads,
        } = self;
        for (part, o) in std::iter::once(backbone)
            .chain(progress.as_mut())
            .chain(heads)
        {
            o.load_state(&saved, &format!("{part}:"), &path)?;
        }
        Ok(())
    }
}

/// The losses of the steps before the checkpoint `dir` of step `step`.
pub(super) fn read_loss_history(dir: &Path, step: u64) -> anyhow::Result<Vec<LossPoint>> {
    let path = loss_history_path(dir);
    if !path.exists() {
        // A checkpoint of a run from before checkpoints kept their history: it resumes as
        // it did then, its loss.csv from here on.
        eprintln!(
            "warning: {} has no loss history ({}); loss.csv will start at step {step}",
            dir.display(),
            path.display()
        );
        return Ok(Vec::new());
    }
    let losses = super::read_loss_file(&path)?;
    if !losses.iter().map(|p| p.step).eq(0..step) {
        anyhow::bail!(
            "{}: the loss history of a step-{step} checkpoint must hold steps 0 to {}",
            path.display(),
            step.saturating_sub(1)
        );
    }
    Ok(losses)
}

/// Keep the newest `keep` checkpoints of a run.
fn prune_checkpoints(out: &Path, keep: usize) {
    let Ok(entries) = std::fs::read_dir(checkpoint_root(out)) else {
        return;
    };
    let mut steps: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("step-"))
        })
        .collect();
    steps.sort();
    let n = steps.len().saturating_sub(keep);
    for old in steps.into_iter().take(n) {
        let _ = std::fs::remove_dir_all(&old);
        let _ = std::fs::remove_file(loss_history_path(&old));
        let _ = std::fs::remove_file(optimiser_state_path(&old));
    }
}
