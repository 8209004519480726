//! Training on a frozen backbone (paper §IV-C): `must expand` adds a skill's action head and
//! a progress output of its own; `must finetune` refines one skill's head (and its progress
//! output). Only those parameters get an optimiser; the backbone, every other head and every
//! other progress output are never written, so they come out bit for bit as they went in.

mod cache;
pub mod open_loop;
pub mod pipeline;
pub mod recipe;

pub use self::cache::FeatureCache;

use backbone::Model;
use tch::{Kind, Tensor, nn};

use crate::train::{Adam, LossPoint, Samples, batch_indices, chunk_weights, learning_rate};

/// Which progress output a run trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProgressTarget {
    /// None: the skill's progress output stays as it is.
    Keep,
    /// The skill's own progress output (`model.progress_outputs[i]`).
    Own(usize),
    /// A shared skill's own output read in place of its row (`model.progress_overrides[i]`).
    Override(usize),
    /// Row `i` of the shared progress head, reading its frozen pooled token.
    SharedRow(usize),
}

/// What one frozen run trains, and on which dataset column.
#[derive(Clone, Copy, Debug)]
pub struct Targets {
    /// Index into `model.heads` of the head to train.
    pub head: usize,
    pub progress: ProgressTarget,
    /// The skill's index among the dataset's skills (its samples and progress labels).
    pub column: usize,
    /// Train the head on every skill's samples, not the column's alone (a single head).
    pub every_skill: bool,
    /// Train the head at all (`finetune --progress-only` keeps it bit for bit).
    pub train_head: bool,
}

/// How a frozen run trains.
#[derive(Clone, Debug)]
pub struct FrozenOptions {
    pub steps: u64,
    pub batch_size: i64,
    pub learning_rate: f64,
    /// The progress output's peak rate (the same schedule as the head's).
    pub progress_learning_rate: f64,
    pub seed: u64,
}

/// A fine-tuned row of the shared progress head, trained apart and written back at the end.
struct Row {
    vs: nn::VarStore,
    weight: Tensor,
    bias: Tensor,
    index: i64,
}

/// The shared progress head's output layer, whose rows a fine-tuned row comes from and
/// goes back to.
fn shared_out(model: &Model) -> &nn::Linear {
    model
        .progress
        .as_ref()
        .expect("a shared row needs the shared progress head")
        .module
        .out_layer()
}

impl Row {
    fn new(model: &Model, index: usize) -> Row {
        let out = shared_out(model);
        let vs = nn::VarStore::new(model.device());
        let i = index as i64;
        let weight = vs.root().var_copy("weight", &out.ws.narrow(0, i, 1));
        let bias = vs.root().var_copy(
            "bias",
            &out.bs
                .as_ref()
                .expect("the progress layer has a bias")
                .narrow(0, i, 1),
        );
        Row {
            vs,
            weight,
            bias,
            index: i,
        }
    }

    fn forward(&self, pooled: &Tensor) -> Tensor {
        (pooled.matmul(&self.weight.transpose(0, 1)) + &self.bias).sigmoid()
    }

    /// Write the trained row into the shared layer. Only that row's numbers change: every
    /// other output of the layer is its own row's dot product, computed as before.
    fn write_back(&self, model: &Model) {
        let out = shared_out(model);
        tch::no_grad(|| {
            let mut row = out.ws.narrow(0, self.index, 1);
            row.copy_(&self.weight);
            if let Some(b) = &out.bs {
                let mut cell = b.narrow(0, self.index, 1);
                cell.copy_(&self.bias);
            }
        });
    }
}

/// Train `targets` of `model` from `cache` (the frozen backbone's outputs for `samples`),
/// weighing the action loss along a chunk by `chunk_decay` as the backbone was trained
/// (`[training]` of its model.toml). `tick(step, point)` is called after every step.
pub fn train_parts(
    model: &mut Model,
    samples: &Samples,
    cache: &FeatureCache,
    targets: Targets,
    opts: &FrozenOptions,
    chunk_decay: Option<f64>,
    mut tick: impl FnMut(u64, &LossPoint),
) -> anyhow::Result<Vec<LossPoint>> {
    let device = model.device();
    let every: Vec<i64>;
    let skill_rows = if targets.every_skill {
        every = samples.by_skill.concat();
        &every
    } else {
        &samples.by_skill[targets.column]
    };
    if skill_rows.is_empty() {
        anyhow::bail!(
            "the demonstrations hold no step of skill `{}`",
            model.heads[targets.head].0
        );
    }
    let all_rows: Vec<i64> = (0..cache.len()).collect();
    let weights = chunk_weights(model.config.chunk_len, chunk_decay).to_device(device);
    let labels = samples
        .progress
        .narrow(1, targets.column as i64, 1)
        .to_device(device);
    let row = match targets.progress {
        ProgressTarget::SharedRow(i) => Some(Row::new(model, i)),
        _ => None,
    };
    let mut head_opt = Adam::new(&model.heads[targets.head].1.vs);
    let mut progress_opt = match targets.progress {
        ProgressTarget::Keep => None,
        ProgressTarget::Own(i) => Some(Adam::new(&model.progress_outputs[i].1.vs)),
        ProgressTarget::Override(i) => Some(Adam::new(&model.progress_overrides[i].1.vs)),
        ProgressTarget::SharedRow(_) => Some(Adam::new(&row.as_ref().expect("built above").vs)),
    };
    // The head and the progress output draw their batches from streams of their own.
    let progress_seed = opts.seed ^ 0x5E_ED0F_9A0C;
    let mut losses = Vec::new();
    for step in 0..opts.steps {
        let lr = learning_rate(opts.learning_rate, step, opts.steps);
        let idx = Tensor::from_slice(&batch_indices(skill_rows, opts.batch_size, opts.seed, step))
            .to_device(device);
        let input = match model.heads[targets.head].1.module.reads {
            backbone::HeadInput::Readouts => cache.readouts.index_select(0, &idx),
            backbone::HeadInput::Tokens => cache
                .tokens
                .as_ref()
                .expect("cached with tokens")
                .index_select(0, &idx),
        };
        let target = samples
            .skill_chunks
            .index_select(0, &idx.to_device(tch::Device::Cpu));
        // A kept head is still measured, so that loss.csv says what it does on these data.
        let action_loss = if targets.train_head {
            let pred = model.heads[targets.head].1.module.forward(&input);
            let loss = ((pred - target.to_device(device)).abs() * &weights).mean(Kind::Float);
            head_opt.zero_grad();
            loss.backward();
            head_opt.step(lr);
            loss
        } else {
            let pred = tch::no_grad(|| model.heads[targets.head].1.module.forward(&input));
            ((pred - target.to_device(device)).abs() * &weights).mean(Kind::Float)
        };

        let progress_loss = match (&targets.progress, progress_opt.as_mut()) {
            (ProgressTarget::Keep, _) | (_, None) => None,
            (target, Some(opt)) => {
                let idx = Tensor::from_slice(&batch_indices(
                    &all_rows,
                    opts.batch_size,
                    progress_seed,
                    step,
                ))
                .to_device(device);
                let want = labels.index_select(0, &idx);
                // An added skill's own output learns on the logit (binary cross-entropy
                // on the soft label), a row of the shared head on ρ (L1). Why: at L1 on ρ
                // the sigmoid passes no gradient once it reads 1.0, and on a backbone
                // trained on four boxes and both goal modes the new output settled at
                // ρ_center = 1.0 on every frame (the median of its labels) at any rate and
                // from any start: center-n-pack 9/40 and 12/40, against 37/40 and 39/40
                // on the logit (docs/experiments.md).
                let own = match target {
                    ProgressTarget::Own(i) => Some(&model.progress_outputs[*i].1),
                    ProgressTarget::Override(i) => Some(&model.progress_overrides[*i].1),
                    _ => None,
                };
                let (got, bce) = match own {
                    Some(own) => {
                        let tokens = cache.tokens.as_ref().expect("cached with tokens");
                        let z = own.module.logits(&tokens.index_select(0, &idx));
                        let bce = z.binary_cross_entropy_with_logits::<Tensor>(
                            &want,
                            None,
                            None,
                            tch::Reduction::Mean,
                        );
                        (z.sigmoid(), Some(bce))
                    }
                    None => {
                        let pooled = cache.pooled.as_ref().expect("MuST caches the pooled token");
                        let got = row
                            .as_ref()
                            .expect("built above")
                            .forward(&pooled.index_select(0, &idx));
                        (got, None)
                    }
                };
                // The figure reported (and checked for divergence) is L1 on ρ either way.
                let l1 = (got - &want).abs().mean(Kind::Float);
                let loss = bce.unwrap_or_else(|| l1.shallow_clone());
                opt.zero_grad();
                loss.backward();
                opt.step(learning_rate(opts.progress_learning_rate, step, opts.steps));
                Some(l1.double_value(&[]))
            }
        };
        let point = LossPoint {
            step,
            action: action_loss.double_value(&[]),
            progress: progress_loss.unwrap_or(0.0),
        };
        if !(point.action.is_finite() && point.progress.is_finite()) {
            return Err(crate::exit::RuntimeFailure(format!(
                "training diverged at step {step} (action loss {}, progress loss {})",
                point.action, point.progress
            ))
            .into());
        }
        losses.push(point);
        tick(step, &point);
    }
    if let Some(row) = &row {
        row.write_back(model);
    }
    Ok(losses)
}
