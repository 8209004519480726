//! The heads in plain Rust: attention pooling, the action heads, the progress head and the
//! progress outputs of added skills; and [`NativeModel`], the whole model's inference.

use tch::Tensor;

use super::kernels;
use super::{LayerNorm, Linear, NativeBackbone, Row, values};
use crate::layers::AttentionPool;
use crate::model::{ActionHead, HeadInput, Model, Observation, Outputs};

/// [`AttentionPool`]: a learned probe attends over a sample's tokens.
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
    fn of(p: &AttentionPool) -> Pool {
        let q = Linear::of(&p.q);
        let mut query = Vec::new();
        q.forward(&values(&p.probe), 1, &mut query);
        Pool {
            query,
            kv: Linear::of(&p.kv),
            proj: Linear::of(&p.proj),
            ln: LayerNorm::of(&p.ln),
            heads: p.heads as usize,
        }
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
    shape: [i64; 2],
}

impl Head {
    fn of(h: &ActionHead) -> Head {
        Head {
            pool: Pool::of(&h.pool),
            hidden: Linear::of(&h.hidden),
            out: Linear::of(&h.out),
            reads: h.reads,
            shape: [h.chunk_len, h.action_dim],
        }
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

/// [`Model`]'s inference in plain Rust (experimental): [`Model::forward_all`]'s outputs.
#[derive(Debug, Clone)]
pub struct NativeModel {
    backbone: NativeBackbone,
    readouts: usize,
    progress: Vec<Progress>,
    heads: Vec<Head>,
}

impl NativeModel {
    pub fn of(model: &Model) -> NativeModel {
        let mut progress = Vec::new();
        if let Some(p) = &model.progress {
            progress.push(Progress {
                pool: Pool::of(&p.module.pool),
                hidden: None,
                out: Linear::of(&p.module.out),
                tokens: false,
            });
        }
        for (_, p) in &model.progress_outputs {
            progress.push(Progress {
                pool: Pool::of(&p.module.pool),
                hidden: Some(Linear::of(&p.module.hidden)),
                out: Linear::of(&p.module.out),
                tokens: true,
            });
        }
        NativeModel {
            backbone: NativeBackbone::of(&model.backbone.module, &model.config),
            readouts: model.config.readouts as usize,
            progress,
            heads: model
                .heads
                .iter()
                .map(|(_, h)| Head::of(&h.module))
                .collect(),
        }
    }

    /// [`Model::forward_all`]: the backbone, the progress (absent for a single-head model)
    /// and every head's chunk.
    pub fn forward_all(&self, obs: &Observation) -> Outputs {
        let tokens = self.backbone.tokens(obs);
        let b = self.samples(&tokens).count() as i64;
        let every: Vec<&Progress> = self.progress.iter().collect();
        Outputs {
            progress: (!every.is_empty())
                .then(|| Tensor::from_slice(&self.progress_rows(&tokens, &every)).view([b, -1])),
            chunks: (0..self.heads.len())
                .map(|h| {
                    let shape = self.heads[h].shape;
                    let chunks: Vec<f32> = self
                        .samples(&tokens)
                        .flat_map(|(sample, _)| self.chunk_of(h, sample))
                        .collect();
                    Tensor::from_slice(&chunks).view([b, shape[0], shape[1]])
                })
                .collect(),
        }
    }

    /// [`Backbone::forward_tokens`](crate::Backbone::forward_tokens).
    pub fn forward_tokens(&self, obs: &Observation) -> Tensor {
        self.backbone.forward_tokens(obs)
    }

    /// [`Model::progress_upto`]: the shared head's columns, then as many added skills' own
    /// outputs as `columns` takes; `None` for a single-head model.
    pub fn progress_upto(&self, tokens: &Tensor, columns: usize) -> Option<Tensor> {
        let values = values(tokens);
        let b = self.samples(&values).count() as i64;
        let rows = self.progress_of(&values, columns)?;
        Some(Tensor::from_slice(&rows).view([b, -1]))
    }

    /// [`Model::head_chunk`]: head `index`'s normalised chunks `[B, H, A]`.
    pub fn head_chunk(&self, index: usize, tokens: &Tensor) -> Tensor {
        let head = &self.heads[index];
        let values = values(tokens);
        let b = self.samples(&values).count() as i64;
        let chunks: Vec<f32> = self
            .samples(&values)
            .flat_map(|(sample, _)| self.chunk_of(index, sample))
            .collect();
        Tensor::from_slice(&chunks).view([b, head.shape[0], head.shape[1]])
    }

    /// Every output token of each row, `[B, T, D]` row-major (see
    /// [`NativeBackbone::tokens_of`]).
    pub fn tokens_of(&self, rows: &[Row]) -> Vec<f32> {
        self.backbone.tokens_of(rows)
    }

    /// [`progress_upto`](Self::progress_upto) of tokens `[B, T, D]`: `[B, columns']`
    /// row-major, `None` for a single-head model.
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

    /// How many action heads the model has.
    pub fn heads(&self) -> usize {
        self.heads.len()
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

    /// The outputs of `parts`, in turn, for each sample: `[B, columns]`, row-major.
    fn progress_rows(&self, tokens: &[f32], parts: &[&Progress]) -> Vec<f32> {
        let mut out = Vec::new();
        for (sample, readouts) in self.samples(tokens) {
            for p in parts {
                let pooled = p.pool.forward(if p.tokens { sample } else { readouts });
                let mut y = dense(&pooled, p.hidden.as_ref(), &p.out);
                kernels::sigmoid_all(&mut y);
                out.extend(y);
            }
        }
        out
    }
}
