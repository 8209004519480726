//! The model's inference in plain Rust, on a CPU: the same function as the tch model's
//! forward pass (`backbone`), computed with one matrix product per layer and loops over
//! plain buffers instead of some 150 libtorch calls. At the shipped model's size (48 × 60
//! images, 64 wide, 2 layers) a libtorch call's dispatch costs more than its arithmetic,
//! which is what bounds the tch forward at batch 1.
//!
//! The weights come from the model's folder ([`NativeModel::load`]) or from a model held in
//! memory ([`NativeModel::from_parts`]), taken by name and by the shape the config gives.
//! The numbers agree with the tch forward to rounding (`backbone`'s tests hold it to 1e-4),
//! not bit for bit: the matrix products sum in another order.

use crate::config::ModelConfig;
use crate::file::CheckpointError;
use crate::weights::Weights;

mod heads;
mod kernels;
mod load;
mod stem;

pub use self::heads::NativeModel;
use self::kernels::Packed;
pub use self::load::Parts;
use self::stem::Stem;

/// A linear layer, its weights packed for the kernel.
type Linear = Packed;

impl Packed {
    /// The linear layer `name` (`name.weight` `[outputs, inputs]`, `name.bias`).
    fn load(
        w: &mut Weights,
        name: &str,
        inputs: usize,
        outputs: usize,
    ) -> Result<Packed, CheckpointError> {
        let weight = w.take(&format!("{name}.weight"), &[outputs, inputs])?;
        let bias = w.take(&format!("{name}.bias"), &[outputs])?;
        Ok(Packed::new(&weight, bias, inputs, outputs))
    }
}

#[derive(Debug, Clone)]
struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl LayerNorm {
    /// The layer norm `name` over `d` numbers.
    fn load(w: &mut Weights, name: &str, d: usize) -> Result<LayerNorm, CheckpointError> {
        Ok(LayerNorm {
            weight: w.take(&format!("{name}.weight"), &[d])?,
            bias: w.take(&format!("{name}.bias"), &[d])?,
        })
    }

    /// Each row of `x` `[m, d]` normalised (ε 1e-5, as `nn::layer_norm` has it).
    fn forward(&self, x: &[f32], y: &mut Vec<f32>) {
        y.clear();
        y.resize(x.len(), 0.0);
        kernels::layer_norm(x, &self.weight, &self.bias, y);
    }
}

/// Scratch buffers a forward pass reuses.
#[derive(Debug, Default)]
struct Scratch {
    features: Vec<f32>,
    /// One image's height and object mask, channel by channel.
    heights: Vec<f32>,
    mask: Vec<f32>,
    col: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
    attention: kernels::AttentionScratch,
}

#[derive(Debug, Clone)]
struct Layer {
    ln1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    heads: usize,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Layer {
    /// Block `p` (`layers.<i>`) of a model `cfg` describes.
    fn load(w: &mut Weights, p: &str, cfg: &ModelConfig) -> Result<Layer, CheckpointError> {
        let d = cfg.dim as usize;
        let hidden = (cfg.mlp_ratio * cfg.dim) as usize;
        Ok(Layer {
            ln1: LayerNorm::load(w, &format!("{p}.ln1"), d)?,
            qkv: Linear::load(w, &format!("{p}.attn.qkv"), d, 3 * d)?,
            proj: Linear::load(w, &format!("{p}.attn.proj"), d, d)?,
            heads: cfg.heads as usize,
            ln2: LayerNorm::load(w, &format!("{p}.ln2"), d)?,
            fc1: Linear::load(w, &format!("{p}.fc1"), d, hidden)?,
            fc2: Linear::load(w, &format!("{p}.fc2"), hidden, d)?,
        })
    }

    /// `x` `[samples · t, d]` in place; within a sample, token `i` attends to the first
    /// `visible[i]` tokens. The linear layers take every sample's tokens in one product;
    /// each output row is summed in the same order whatever the other rows, so a sample's
    /// result does not depend on the batch it is in.
    fn forward(&self, x: &mut [f32], samples: usize, visible: &[usize], s: &mut Scratch) {
        let t = visible.len();
        let rows = samples * t;
        let d = x.len() / rows;
        let (heads, dh) = (self.heads, d / self.heads);
        self.ln1.forward(x, &mut s.a);
        self.qkv.forward(&s.a, rows, &mut s.b);
        s.c.clear();
        s.c.resize(rows * d, 0.0);
        for sample in 0..samples {
            let qkv = &s.b[sample * t * 3 * d..][..t * 3 * d];
            let out = &mut s.c[sample * t * d..][..t * d];
            for hd in 0..heads {
                let at = (hd * dh, d + hd * dh, 2 * d + hd * dh);
                kernels::attend(
                    qkv,
                    at,
                    3 * d,
                    dh,
                    visible,
                    &mut s.attention,
                    &mut out[hd * dh..],
                    d,
                );
            }
        }
        self.proj.forward(&s.c, rows, &mut s.a);
        x.iter_mut().zip(&s.a).for_each(|(x, a)| *x += a);
        self.ln2.forward(x, &mut s.a);
        self.fc1.forward(&s.a, rows, &mut s.b);
        kernels::gelu_all(&mut s.b);
        self.fc2.forward(&s.b, rows, &mut s.a);
        x.iter_mut().zip(&s.a).for_each(|(x, a)| *x += a);
    }
}

/// The backbone's weights as plain buffers, and its forward pass for inference.
#[derive(Debug, Clone)]
pub struct NativeBackbone {
    pick: Stem,
    pack: Stem,
    proprio: Linear,
    proprio_pos: Vec<f32>,
    /// `[vocabulary, D]`.
    words: Vec<f32>,
    words_pos: Vec<f32>,
    /// The goal image's linear layer and position (models with the goal-image path).
    goal_image: Option<(Linear, Vec<f32>)>,
    readouts: Vec<f32>,
    layers: Vec<Layer>,
    ln: LayerNorm,
    /// Token `i` sees the first `visible[i]` tokens (the block-wise mask).
    visible: Vec<usize>,
    dim: usize,
    height: usize,
    width: usize,
}

impl NativeBackbone {
    /// The backbone part (`backbone.safetensors`) of a model `cfg` describes.
    pub fn load(w: &mut Weights, cfg: &ModelConfig) -> Result<NativeBackbone, CheckpointError> {
        let (task, obs) = (cfg.task_tokens() as usize, cfg.obs_tokens() as usize);
        let t = cfg.total_tokens() as usize;
        let visible = (0..t)
            .map(|i| {
                if i < task {
                    task
                } else if i < task + obs {
                    task + obs
                } else {
                    t
                }
            })
            .collect();
        let d = cfg.dim as usize;
        let goal_image = match cfg.goal_image {
            true => Some((
                Linear::load(w, "goal_image", cfg.goal_features() as usize, d)?,
                w.take("goal_image_pos", &[1, d])?,
            )),
            false => None,
        };
        Ok(NativeBackbone {
            pick: Stem::load(w, "pick_stem", cfg)?,
            pack: Stem::load(w, "pack_stem", cfg)?,
            proprio: Linear::load(w, "proprio", cfg.proprio_dim as usize, d)?,
            proprio_pos: w.take("proprio_pos", &[1, d])?,
            words: w.take("words.weight", &[crate::config::VOCAB.len(), d])?,
            words_pos: w.take("words_pos", &[cfg.goal_tokens as usize, d])?,
            goal_image,
            readouts: w.take("readouts", &[cfg.readouts as usize, d])?,
            layers: (0..cfg.layers)
                .map(|i| Layer::load(w, &format!("layers.{i}"), cfg))
                .collect::<Result<_, _>>()?,
            ln: LayerNorm::load(w, "ln", d)?,
            visible,
            dim: d,
            height: cfg.image_height as usize,
            width: cfg.image_width as usize,
        })
    }

    /// Tokens per sample and their width.
    pub fn shape(&self) -> (usize, usize) {
        (self.visible.len(), self.dim)
    }

    /// Every output token of each row, `[B, T, D]` row-major. A row's tokens are the same,
    /// bit for bit, whichever rows it is computed with.
    pub fn tokens_of(&self, rows: &[Row]) -> Vec<f32> {
        let mut s = SCRATCH
            .lock()
            .map(|mut p| p.pop())
            .ok()
            .flatten()
            .unwrap_or_default();
        let tokens = self.forward_rows(rows, &mut s);
        if let Ok(mut pool) = SCRATCH.lock() {
            pool.push(s);
        }
        tokens
    }

    fn forward_rows(&self, rows: &[Row], s: &mut Scratch) -> Vec<f32> {
        let (d, hw) = (self.dim, self.height * self.width);
        let t = self.visible.len();
        let mut x = Vec::with_capacity(rows.len() * t * d);
        let mut y = Vec::with_capacity(t * d);
        for row in rows {
            for (k, &w) in row.goal.iter().enumerate() {
                let w = w as usize;
                x.extend((0..d).map(|c| self.words[w * d + c] + self.words_pos[k * d + c]));
            }
            let (h, wd) = (self.height, self.width);
            if let Some((linear, pos)) = &self.goal_image {
                goal_features(row.goal_image, h, wd, &mut s.features);
                linear.forward(&s.features, 1, &mut y);
                x.extend(y.iter().zip(pos).map(|(a, b)| a + b));
            }
            self.pick.forward(&row.pick[..2 * hw], h, wd, s, &mut x);
            self.pack.forward(&row.pack[..2 * hw], h, wd, s, &mut x);
            self.proprio.forward(row.proprio, 1, &mut y);
            x.extend(y.iter().zip(&self.proprio_pos).map(|(a, b)| a + b));
            x.extend_from_slice(&self.readouts);
        }
        debug_assert_eq!(x.len(), rows.len() * t * d);
        for layer in &self.layers {
            layer.forward(&mut x, rows.len(), &self.visible, s);
        }
        self.ln.forward(&x, &mut y);
        y
    }
}

/// The goal-image features (`backbone::layers::goal_features`) of one goal image `[2, H, W]`
/// into `out` (zeros for `None`, an instruction-only row): the share of goal-patch pixels in
/// each pooled square, row-major.
fn goal_features(image: Option<&[u8]>, h: usize, w: usize, out: &mut Vec<f32>) {
    let pool = crate::config::GOAL_POOL as usize;
    let (rows, cols) = (h / pool, w / pool);
    out.clear();
    out.resize(rows * cols, 0.0);
    let Some(image) = image else { return };
    let mask = &image[h * w..][..h * w];
    for (i, v) in out.iter_mut().enumerate() {
        let (r, c) = (i / cols, i % cols);
        let mut count = 0u32;
        for y in r * pool..(r + 1) * pool {
            let line = &mask[y * w + c * pool..][..pool];
            count += line
                .iter()
                .filter(|&&m| m as i64 == crate::config::GOAL_CLASS)
                .count() as u32;
        }
        *v = count as f32 / (pool * pool) as f32;
    }
}

/// One sample's inputs as the host holds them: both cameras' images `[2, H, W]` (height,
/// class id), the normalised proprio, the instruction's token ids and, where the goal is an
/// image, that image `[2, H, W]`.
#[derive(Clone, Copy, Debug)]
pub struct Row<'a> {
    pub pick: &'a [u8],
    pub pack: &'a [u8],
    pub proprio: &'a [f32],
    pub goal: &'a [i64],
    pub goal_image: Option<&'a [u8]>,
}

/// Buffers kept from one forward pass to the next, one set per pass running at once (a
/// pool rather than per thread: eval runs its passes on threads that live one tick).
static SCRATCH: std::sync::Mutex<Vec<Scratch>> = std::sync::Mutex::new(Vec::new());
