//! The backbone's forward pass in plain Rust, for inference (experimental, not used by
//! `eval` yet): the same function as [`Backbone::forward_tokens`], computed with one matrix
//! product per layer and loops over plain buffers instead of some 150 libtorch calls. At
//! the shipped model's size (48 × 60 images, 64 wide, 2 layers) a libtorch call's dispatch
//! costs more than its arithmetic, which is what bounds the tch forward at batch 1.
//!
//! The numbers agree with the tch forward to rounding (a test holds it to 1e-4), not bit for
//! bit: the matrix products sum in another order.

use tch::{Kind, Tensor};

use crate::config::ModelConfig;
use crate::layers::Block;
use crate::model::{Backbone, Observation};

mod heads;
mod kernels;
mod stem;

pub use self::heads::NativeModel;
use self::kernels::Packed;
use self::stem::Stem;

/// A tensor's values, row-major.
fn values(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_kind(Kind::Float).contiguous().view([-1]);
    Vec::<f32>::try_from(&t).expect("a float tensor")
}

/// A layer's weights `[out, ...]` and its bias (zeros where it has none), row-major.
fn weight_and_bias(ws: &Tensor, bs: &Option<Tensor>) -> (Vec<f32>, Vec<f32>) {
    let outputs = ws.size()[0] as usize;
    let bias = bs.as_ref().map_or_else(|| vec![0.0; outputs], values);
    (values(ws), bias)
}

/// A linear layer, its weights packed for the kernel.
type Linear = Packed;

impl Packed {
    fn of(l: &tch::nn::Linear) -> Packed {
        let size = l.ws.size();
        let (weight, bias) = weight_and_bias(&l.ws, &l.bs);
        Packed::new(&weight, bias, size[1] as usize, size[0] as usize)
    }
}

#[derive(Debug, Clone)]
struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl LayerNorm {
    fn of(l: &tch::nn::LayerNorm) -> LayerNorm {
        let d = l.normalized_shape[0] as usize;
        LayerNorm {
            weight: l.ws.as_ref().map(values).unwrap_or(vec![1.0; d]),
            bias: l.bs.as_ref().map(values).unwrap_or(vec![0.0; d]),
        }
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
    fn of(b: &Block) -> Layer {
        Layer {
            ln1: LayerNorm::of(&b.ln1),
            qkv: Linear::of(&b.attn.qkv),
            proj: Linear::of(&b.attn.proj),
            heads: b.attn.heads as usize,
            ln2: LayerNorm::of(&b.ln2),
            fc1: Linear::of(&b.fc1),
            fc2: Linear::of(&b.fc2),
        }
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

/// [`Backbone`]'s weights as plain buffers, and its forward pass for inference.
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
    pub fn of(b: &Backbone, cfg: &ModelConfig) -> NativeBackbone {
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
        NativeBackbone {
            pick: Stem::of(&b.pick_stem, cfg),
            pack: Stem::of(&b.pack_stem, cfg),
            proprio: Linear::of(&b.proprio),
            proprio_pos: values(&b.proprio_pos),
            words: values(&b.words.ws),
            words_pos: values(&b.words_pos),
            goal_image: b
                .goal_image
                .as_ref()
                .map(|(linear, pos)| (Linear::of(linear), values(pos))),
            readouts: values(&b.readouts),
            layers: b.layers.iter().map(Layer::of).collect(),
            ln: LayerNorm::of(&b.ln),
            visible,
            dim: cfg.dim as usize,
            height: cfg.image_height as usize,
            width: cfg.image_width as usize,
        }
    }

    /// [`Backbone::forward_tokens`]: every output token `[B, T, D]`, after the last
    /// LayerNorm.
    pub fn forward_tokens(&self, obs: &Observation) -> Tensor {
        let b = obs.proprio.size()[0];
        let (t, d) = (self.visible.len() as i64, self.dim as i64);
        Tensor::from_slice(&self.tokens(obs)).view([b, t, d])
    }

    /// The tokens of [`forward_tokens`](Self::forward_tokens), row-major.
    fn tokens(&self, obs: &Observation) -> Vec<f32> {
        self.tokens_of(&HostRows::of(obs).rows())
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

/// [`layers::goal_features`](crate::layers::goal_features) of one goal image `[2, H, W]`
/// into `out` (zeros for `None`, an instruction-only row): the share of goal-patch pixels in
/// each pooled square, row-major.
fn goal_features(image: Option<&[u8]>, h: usize, w: usize, out: &mut Vec<f32>) {
    let pool = crate::layers::GOAL_POOL as usize;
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
                .filter(|&&m| m as i64 == crate::layers::GOAL_CLASS)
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

/// An observation's tensors as the host holds them (byte images, values, token ids), to
/// lend out as [`Row`]s.
pub struct HostRows {
    samples: usize,
    pick: Vec<u8>,
    pack: Vec<u8>,
    proprio: Vec<f32>,
    goal: Vec<i64>,
    goal_image: Option<Vec<u8>>,
}

impl HostRows {
    pub fn of(obs: &Observation) -> HostRows {
        let bytes = |t: &Tensor| {
            Vec::<u8>::try_from(&t.to_kind(Kind::Uint8).contiguous().view([-1]))
                .expect("byte images")
        };
        HostRows {
            samples: obs.proprio.size()[0] as usize,
            pick: bytes(&obs.pick),
            pack: bytes(&obs.pack),
            proprio: values(&obs.proprio),
            goal: Vec::<i64>::try_from(&obs.goal.contiguous().view([-1])).expect("token ids"),
            goal_image: obs.goal_image.as_ref().map(bytes),
        }
    }

    pub fn rows(&self) -> Vec<Row<'_>> {
        let b = self.samples.max(1);
        let (image, p, g) = (
            self.pick.len() / b,
            self.proprio.len() / b,
            self.goal.len() / b,
        );
        (0..self.samples)
            .map(|i| Row {
                pick: &self.pick[i * image..][..image],
                pack: &self.pack[i * image..][..image],
                proprio: &self.proprio[i * p..][..p],
                goal: &self.goal[i * g..][..g],
                goal_image: self.goal_image.as_ref().map(|v| &v[i * image..][..image]),
            })
            .collect()
    }
}

/// Buffers kept from one forward pass to the next, one set per pass running at once (a
/// pool rather than per thread: eval runs its passes on threads that live one tick).
static SCRATCH: std::sync::Mutex<Vec<Scratch>> = std::sync::Mutex::new(Vec::new());

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, nn};

    #[test]
    fn the_native_forward_matches_the_tch_forward_to_rounding() {
        tch::manual_seed(7);
        let cfg = ModelConfig::small();
        let vs = nn::VarStore::new(Device::Cpu);
        let backbone = Backbone::new(vs.root(), &cfg);
        let native = NativeBackbone::of(&backbone, &cfg);
        for b in [1, 3] {
            let obs = Observation::synthetic(&cfg, b);
            let want = tch::no_grad(|| backbone.forward_tokens(&obs));
            let got = native.forward_tokens(&obs);
            assert_eq!(got.size(), want.size());
            let diff = (&got - &want).abs().max().double_value(&[]);
            assert!(diff < 1e-4, "batch {b}: largest difference {diff}");
        }
    }

    #[test]
    fn an_instruction_only_row_and_a_goal_image_row_match_the_tch_forward() {
        tch::manual_seed(9);
        let cfg = ModelConfig::small();
        assert!(cfg.goal_image);
        let vs = nn::VarStore::new(Device::Cpu);
        let backbone = Backbone::new(vs.root(), &cfg);
        let native = NativeBackbone::of(&backbone, &cfg);
        let mut obs = Observation::synthetic(&cfg, 2);
        let with_image = tch::no_grad(|| backbone.forward_tokens(&obs));
        obs.goal_image = None;
        let without = tch::no_grad(|| backbone.forward_tokens(&obs));
        // The goal image is read: the task tokens differ with and without it.
        let task = cfg.task_tokens();
        assert!(!with_image.narrow(1, 0, task).allclose(
            &without.narrow(1, 0, task),
            1e-4,
            1e-4,
            false
        ));
        let diff = (native.forward_tokens(&obs) - &without)
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-4, "largest difference {diff}");
        // A blank goal image is the same as none.
        obs.goal_image = Some(Tensor::zeros(
            [2, 2, cfg.image_height, cfg.image_width],
            (Kind::Uint8, Device::Cpu),
        ));
        let blank = tch::no_grad(|| backbone.forward_tokens(&obs));
        assert!(blank.equal(&without));
    }

    #[test]
    fn the_native_forward_matches_the_shipped_models() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        for name in ["default", "single-head"] {
            let (model, _) = crate::load(&root.join(name), Device::Cpu).expect("a shipped model");
            let native = NativeModel::of(&model);
            tch::manual_seed(3);
            let obs = Observation::synthetic(&model.config, 4);
            let want = tch::no_grad(|| model.forward_all(&obs));
            let got = native.forward_all(&obs);
            // Both engines must give the same outputs, not just agree where both give one:
            // a progress head or a chunk that one side leaves out fails here.
            assert_eq!(
                got.progress.is_some(),
                want.progress.is_some(),
                "{name}: one engine has no progress output"
            );
            assert_eq!(
                want.progress.is_some(),
                name == "default",
                "{name}: progress head"
            );
            if let (Some(g), Some(w)) = (&got.progress, &want.progress) {
                let diff = (g - w).abs().max().double_value(&[]);
                assert!(diff < 1e-4, "{name}: progress differs by {diff}");
            }
            assert_eq!(got.chunks.len(), want.chunks.len(), "{name}: heads");
            assert!(!want.chunks.is_empty(), "{name}: no heads");
            for (g, w) in got.chunks.iter().zip(&want.chunks) {
                let diff = (g - w).abs().max().double_value(&[]);
                assert!(diff < 1e-4, "{name}: a chunk differs by {diff}");
            }
        }
    }

    #[test]
    fn a_rows_tokens_do_not_depend_on_the_rows_beside_it() {
        tch::manual_seed(5);
        let cfg = ModelConfig::small();
        let vs = nn::VarStore::new(Device::Cpu);
        let native = NativeBackbone::of(&Backbone::new(vs.root(), &cfg), &cfg);
        let obs = Observation::synthetic(&cfg, 3);
        let together = native.tokens(&obs);
        let per_row = together.len() / 3;
        for i in 0..3 {
            let alone = native.tokens(&Observation {
                pick: obs.pick.narrow(0, i, 1),
                pack: obs.pack.narrow(0, i, 1),
                proprio: obs.proprio.narrow(0, i, 1),
                goal: obs.goal.narrow(0, i, 1),
                goal_image: obs.goal_image.as_ref().map(|g| g.narrow(0, i, 1)),
            });
            let beside = &together[i as usize * per_row..][..per_row];
            // Bit for bit: a batched evaluation must give each episode batch 1's numbers.
            assert!(
                alone
                    .iter()
                    .zip(beside)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "row {i} differs when computed with the others"
            );
        }
    }

    #[test]
    fn the_native_model_matches_forward_all_to_rounding() {
        tch::manual_seed(11);
        let cfg = ModelConfig::small();
        let skills = ["flip", "pick", "pack"].map(String::from).to_vec();
        let mut model =
            crate::Model::new(cfg.clone(), crate::PolicyKind::Must, skills, Device::Cpu);
        // An added skill: its head reads every token, its progress is an output of its own.
        model.add_skill("center");
        let native = NativeModel::of(&model);
        for b in [1, 2] {
            let obs = Observation::synthetic(&cfg, b);
            let want = tch::no_grad(|| model.forward_all(&obs));
            let got = native.forward_all(&obs);
            let (w, g) = (want.progress.unwrap(), got.progress.unwrap());
            assert_eq!(g.size(), w.size());
            let diff = (&g - &w).abs().max().double_value(&[]);
            assert!(diff < 1e-4, "batch {b}: progress differs by {diff}");
            assert_eq!(got.chunks.len(), want.chunks.len());
            for (g, w) in got.chunks.iter().zip(&want.chunks) {
                assert_eq!(g.size(), w.size());
                let diff = (g - w).abs().max().double_value(&[]);
                assert!(diff < 1e-4, "batch {b}: a chunk differs by {diff}");
            }
            // The pieces eval runs: the tokens, some progress columns, one head.
            let tokens = native.forward_tokens(&obs);
            let want_tokens = tch::no_grad(|| model.backbone.module.forward_tokens(&obs));
            for columns in [2, 4] {
                let g = native.progress_upto(&tokens, columns).unwrap();
                let w = tch::no_grad(|| model.progress_upto(&want_tokens, columns)).unwrap();
                assert_eq!(g.size(), w.size(), "{columns} columns");
                assert!((&g - &w).abs().max().double_value(&[]) < 1e-4);
            }
            for head in [0, 3] {
                let g = native.head_chunk(head, &tokens);
                let w = tch::no_grad(|| model.head_chunk(head, &want_tokens));
                assert!(
                    (&g - &w).abs().max().double_value(&[]) < 1e-4,
                    "head {head}"
                );
            }
        }
    }
}
