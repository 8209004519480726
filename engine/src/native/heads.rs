//! The heads in plain Rust: attention pooling, the action heads, the progress head and the
//! progress outputs of added skills; and [`NativeModel`], the whole model's inference.

use super::kernels;
use super::{LayerNorm, Linear, NativeBackbone, Row};
use crate::config::ModelConfig;
use crate::file::{CheckpointError, HeadInput};
use crate::weights::Weights;

/// Attention pooling (`backbone::layers::AttentionPool`): a learned probe attends over a
/// sample's tokens.
#[derive(Debug, Clone)]
struct Pool {
    /// The probe's query, `q(probe)`: a constant of the weights, made once.
    query: Vec<f32>,
    kv: Linear,
    proj: Linear,
    ln: LayerNorm,
    heads: usize,
}

impl Pool {
    /// The pool `pool` of a part of a model `cfg` describes.
    fn load(w: &mut Weights, cfg: &ModelConfig) -> Result<Pool, CheckpointError> {
        let d = cfg.dim as usize;
        let q = Linear::load(w, "pool.q", d, d)?;
        let mut query = Vec::new();
        q.forward(&w.take("pool.probe", &[1, 1, d])?, 1, &mut query);
        Ok(Pool {
            query,
            kv: Linear::load(w, "pool.kv", d, 2 * d)?,
            proj: Linear::load(w, "pool.proj", d, d)?,
            ln: LayerNorm::load(w, "pool.ln", d)?,
            heads: cfg.heads as usize,
        })
    }

    /// One sample's tokens `[r, D]` → the pooled token `[D]`.
    fn forward(&self, x: &[f32]) -> Vec<f32> {
        let d = self.query.len();
        let r = x.len() / d;
        let dh = d / self.heads;
        let mut kv = Vec::new();
        self.kv.forward(x, r, &mut kv);
        let scale = 1.0 / (dh as f32).sqrt();
        let mut out = vec![0f32; d];
        let mut att = vec![0f32; r];
        for h in 0..self.heads {
            let q = &self.query[h * dh..][..dh];
            for (j, a) in att.iter_mut().enumerate() {
                let k = &kv[j * 2 * d + h * dh..][..dh];
                *a = q.iter().zip(k).map(|(q, k)| q * k).sum::<f32>() * scale;
            }
            kernels::softmax(&mut att);
            let o = &mut out[h * dh..][..dh];
            for (j, &p) in att.iter().enumerate() {
                let v = &kv[j * 2 * d + d + h * dh..][..dh];
                o.iter_mut().zip(v).for_each(|(o, v)| *o += p * v);
            }
        }
        let mut projected = Vec::new();
        self.proj.forward(&out, 1, &mut projected);
        let mut pooled = Vec::new();
        self.ln.forward(&projected, &mut pooled);
        pooled
    }
}

/// A pooled token through a hidden GELU layer and an output layer.
fn dense(pooled: &[f32], hidden: Option<&Linear>, out: &Linear) -> Vec<f32> {
    let mut h = Vec::new();
    let input = match hidden {
        Some(l) => {
            l.forward(pooled, 1, &mut h);
            kernels::gelu_all(&mut h);
            &h[..]
        }
        None => pooled,
    };
    let mut y = Vec::new();
    out.forward(input, 1, &mut y);
    y
}

#[derive(Debug, Clone)]
struct Head {
    pool: Pool,
    hidden: Linear,
    out: Linear,
    reads: HeadInput,
    /// `[H, A]`: actions per chunk, numbers per action.
    shape: [usize; 2],
}

impl Head {
    /// An action head's part (`heads/<skill>.safetensors`), reading `reads`.
    fn load(mut w: Weights, reads: HeadInput, cfg: &ModelConfig) -> Result<Head, CheckpointError> {
        let (d, hidden) = (cfg.dim as usize, cfg.head_hidden() as usize);
        let shape = [cfg.chunk_len as usize, cfg.action_dim as usize];
        let head = Head {
            pool: Pool::load(&mut w, cfg)?,
            hidden: Linear::load(&mut w, "hidden", d, hidden)?,
            out: Linear::load(&mut w, "out", hidden, shape[0] * shape[1])?,
            reads,
            shape,
        };
        w.finish()?;
        Ok(head)
    }
}

/// A pool, maybe a hidden layer, and an output layer read through a sigmoid.
#[derive(Debug, Clone)]
struct Progress {
    pool: Pool,
    hidden: Option<Linear>,
    out: Linear,
    /// Every token (an added skill's own output) or the readouts (the shared head).
    tokens: bool,
}

impl Progress {
    /// The shared progress head's part (`progress.safetensors`), one output per skill.
    fn shared(
        mut w: Weights,
        skills: usize,
        cfg: &ModelConfig,
    ) -> Result<Progress, CheckpointError> {
        let d = cfg.dim as usize;
        let p = Progress {
            pool: Pool::load(&mut w, cfg)?,
            hidden: None,
            out: Linear::load(&mut w, "out", d, skills)?,
            tokens: false,
        };
        w.finish()?;
        Ok(p)
    }

    /// An added skill's own progress output (`progress/<skill>.safetensors`).
    fn own(mut w: Weights, cfg: &ModelConfig) -> Result<Progress, CheckpointError> {
        let (d, hidden) = (cfg.dim as usize, cfg.head_hidden() as usize);
        let p = Progress {
            pool: Pool::load(&mut w, cfg)?,
            hidden: Some(Linear::load(&mut w, "hidden", d, hidden)?),
            out: Linear::load(&mut w, "out", hidden, 1)?,
            tokens: true,
        };
        w.finish()?;
        Ok(p)
    }
}

/// The whole model's inference in plain Rust: the backbone's tokens, the progress estimates
/// and each action head's chunk, as the tch model's forward pass gives them.
#[derive(Debug, Clone)]
pub struct NativeModel {
    backbone: NativeBackbone,
    readouts: usize,
    progress: Vec<Progress>,
    /// Own outputs read in place of the shared head's columns (`ProgressPart::Override`).
    overrides: Vec<(Progress, usize)>,
    heads: Vec<Head>,
}

impl NativeModel {
    /// The model of `parts`, which `cfg` describes (see [`Parts`](super::Parts)).
    pub fn from_parts(
        cfg: &ModelConfig,
        parts: super::Parts,
    ) -> Result<NativeModel, CheckpointError> {
        let super::Parts {
            mut backbone,
            progress,
            own_progress,
            overrides,
            heads,
        } = parts;
        let native_backbone = NativeBackbone::load(&mut backbone, cfg)?;
        backbone.finish()?;
        let mut all = Vec::new();
        let mut shared_columns = 0;
        if let Some((w, skills)) = progress {
            all.push(Progress::shared(w, skills, cfg)?);
            shared_columns = skills;
        }
        for w in own_progress {
            all.push(Progress::own(w, cfg)?);
        }
        let overrides = overrides
            .into_iter()
            .map(|(w, column)| {
                let file = w.file().to_path_buf();
                if column >= shared_columns {
                    return Err(crate::file::err(
                        &file,
                        format!(
                            "overrides progress column {column}, but the shared head has {shared_columns}"
                        ),
                    ));
                }
                Ok((Progress::own(w, cfg)?, column))
            })
            .collect::<Result<_, CheckpointError>>()?;
        Ok(NativeModel {
            backbone: native_backbone,
            readouts: cfg.readouts as usize,
            progress: all,
            overrides,
            heads: heads
                .into_iter()
                .map(|(w, reads)| Head::load(w, reads, cfg))
                .collect::<Result<_, _>>()?,
        })
    }

    /// Every output token of each row, `[B, T, D]` row-major (see
    /// [`NativeBackbone::tokens_of`]).
    pub fn tokens_of(&self, rows: &[Row]) -> Vec<f32> {
        self.backbone.tokens_of(rows)
    }

    /// The progress of tokens `[B, T, D]`: the shared head's columns, then as many added
    /// skills' own outputs as `columns` takes (`[B, columns']` row-major, the tch model's
    /// `progress_upto`); `None` for a single-head model.
    pub fn progress_of(&self, tokens: &[f32], columns: usize) -> Option<Vec<f32>> {
        let first = self.progress.first()?;
        let shared = if first.tokens { 0 } else { first.out.outputs };
        let own = columns.saturating_sub(shared);
        let parts: Vec<&Progress> = self
            .progress
            .iter()
            .filter(|p| !p.tokens)
            .chain(self.progress.iter().filter(|p| p.tokens).take(own))
            .collect();
        Some(self.progress_rows(tokens, &parts))
    }

    /// Head `index`'s normalised chunk `H·A` for one sample's tokens `[T, D]`.
    pub fn chunk_of(&self, index: usize, sample: &[f32]) -> Vec<f32> {
        let head = &self.heads[index];
        let (t, d) = self.backbone.shape();
        let input = match head.reads {
            HeadInput::Tokens => sample,
            HeadInput::Readouts => &sample[(t - self.readouts) * d..],
        };
        dense(&head.pool.forward(input), Some(&head.hidden), &head.out)
    }

    /// Head `index`'s chunk shape `[H, A]`.
    pub fn chunk_shape(&self, index: usize) -> [usize; 2] {
        self.heads[index].shape
    }

    /// How many action heads the model has.
    pub fn heads(&self) -> usize {
        self.heads.len()
    }

    /// Tokens per sample and their width, `(T, D)`.
    pub fn token_shape(&self) -> (usize, usize) {
        self.backbone.shape()
    }

    /// Values in one sample's tokens, `T·D`.
    pub fn sample_len(&self) -> usize {
        let (t, d) = self.backbone.shape();
        t * d
    }

    /// Each sample of `tokens` (`[B, T, D]`, row-major): its every token and its readouts.
    fn samples<'t>(&self, tokens: &'t [f32]) -> impl Iterator<Item = (&'t [f32], &'t [f32])> {
        let (t, d) = self.backbone.shape();
        let readouts = self.readouts;
        tokens
            .chunks_exact(t * d)
            .map(move |sample| (sample, &sample[(t - readouts) * d..]))
    }

    /// The outputs of `parts`, in turn, for each sample: `[B, columns]`, row-major, with
    /// each override's output in place of its shared column.
    fn progress_rows(&self, tokens: &[f32], parts: &[&Progress]) -> Vec<f32> {
        let mut out = Vec::new();
        for (sample, readouts) in self.samples(tokens) {
            let start = out.len();
            for p in parts {
                out.extend(Self::progress_part(p, sample, readouts));
            }
            for (p, column) in &self.overrides {
                let y = Self::progress_part(p, sample, readouts);
                out[start + column] = y[0];
            }
        }
        out
    }

    /// One part's outputs for one sample, through the sigmoid.
    fn progress_part(p: &Progress, sample: &[f32], readouts: &[f32]) -> Vec<f32> {
        let pooled = p.pool.forward(if p.tokens { sample } else { readouts });
        let mut y = dense(&pooled, p.hidden.as_ref(), &p.out);
        kernels::sigmoid_all(&mut y);
        y
    }
}
