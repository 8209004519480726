//! The building blocks: image stem, attention, pre-LN transformer block, attention pooling.
//!
//! Every op here has a one-to-one twin in `backbone/reference/must_ref.py`, the PyTorch
//! reference that the parity test runs; change both together.

use tch::{Kind, Tensor, nn, nn::Module};

use crate::config::ModelConfig;
pub use engine::config::{CLOUD_EDGE_FEATURES, CLOUD_FEATURES, GOAL_CLASS, GOAL_POOL};

/// Raw camera images `[B, 2, H, W]` (height 0–255, class id) to stem input `[B, 6, H, W]`:
/// height, object mask, tool mask, goal mask, x and y coordinates in [-1, 1].
pub fn image_features(raw: &Tensor) -> Tensor {
    let (h, w) = (raw.size()[2], raw.size()[3]);
    FixedFeatures::new(h, w, raw.device()).image(raw)
}

/// A goal image `[B, 2, H, W]` (the packing tote with the goal corner marked) → `[B, G]`:
/// the share of goal-patch pixels in each [`GOAL_POOL`]-pixel square, row-major (G = 20 for
/// the cell's 48 × 60 images). Only the mask is read: the empty tote's height is the same in
/// every goal image, so the mark is all it tells. A goal image with no mark (all zeros, what
/// an instruction-only observation passes) gives zeros.
pub fn goal_features(raw: &Tensor) -> Tensor {
    let b = raw.size()[0];
    raw.select(1, 1)
        .eq(GOAL_CLASS)
        .to_kind(Kind::Float)
        .unsqueeze(1)
        .avg_pool2d(
            [GOAL_POOL, GOAL_POOL],
            [GOAL_POOL, GOAL_POOL],
            [0, 0],
            false,
            true,
            None,
        )
        .view([b, -1])
}

/// Second moments are small in image units; this brings them near the means' scale.
const CLOUD_MOMENT_SCALE: f64 = 10.0;

/// The object's points as the height camera sees them, summarised: stem input `[B, 6, H, W]`
/// (see [`image_features`]) → `[B, 11]`: mask area, mean (x, y, height), top height, and the
/// covariance of (x, y, height) over the object's pixels. The covariance carries the upward
/// face's tilt and the footprint's orientation, which a from-scratch conv stem is slow to
/// learn to measure. It is a fixed function of the image (no weights, no privileged state);
/// zeros when no object is in view.
///
/// With `edges`, 8 more: where the object's pixels end along x and y, as the mean ∓ √3 σ
/// (exact for an axis-aligned box, and finer than a pixel since every pixel counts) and as
/// the outermost pixels' centres. A push ends on how far the object's side is from a wall,
/// a difference of two edges the transformer can then read linearly, where from the means
/// and covariances it would have to learn a square root and which side is long.
pub fn object_cloud(features: &Tensor, edges: bool) -> Tensor {
    let (h, w) = (features.size()[2], features.size()[3]);
    FixedFeatures::new(h, w, features.device()).cloud(features, edges)
}

/// The weightless part of the stem, with its constants made once: [`image_features`] and
/// [`object_cloud`] for one image size.
///
/// Every moment of a kind is taken in one reduction over stacked channels (three means, six
/// second moments, five extremes). That sums each channel's pixels in the same order as one
/// reduction per moment would, so the numbers are bit for bit those of the op-by-op form (a
/// test holds it) in a fifth of the calls, which is what an inference at batch 1 pays for.
#[derive(Debug)]
pub struct FixedFeatures {
    /// `[1, 2, H, W]`: each pixel's x and y in [-1, 1], as `linspace` spaces them.
    grid: Tensor,
    /// `[1, 3, 1, 1]`: the class ids of the object, tool and goal masks.
    classes: Tensor,
    /// Channels of the stem input: (x, y, height); the left and right factors of the
    /// second moments xx, xy, yy, xh, yh, hh (of the centred values); x, x, y, y.
    values: Tensor,
    left: Tensor,
    right: Tensor,
    coords: Tensor,
    /// `[1, 4, 1, 1]`: −1, 1, −1, 1, to take the least x and y as the most of their negations.
    signs: Tensor,
    /// The x and y variances among the second moments.
    variances: Tensor,
}

impl FixedFeatures {
    pub fn new(h: i64, w: i64, device: tch::Device) -> FixedFeatures {
        let opts = (Kind::Float, device);
        let xs = Tensor::linspace(-1.0, 1.0, w, opts)
            .view([1, 1, 1, w])
            .expand([1, 1, h, w], false);
        let ys = Tensor::linspace(-1.0, 1.0, h, opts)
            .view([1, 1, h, 1])
            .expand([1, 1, h, w], false);
        let index = |i: &[i64]| Tensor::from_slice(i).to_device(device);
        FixedFeatures {
            grid: Tensor::cat(&[xs, ys], 1),
            classes: Tensor::from_slice(&[1f32, 2.0, 3.0])
                .view([1, 3, 1, 1])
                .to_device(device),
            values: index(&[4, 5, 0]),
            left: index(&[0, 0, 1, 0, 1, 2]),
            right: index(&[0, 1, 1, 2, 2, 2]),
            coords: index(&[4, 4, 5, 5]),
            signs: Tensor::from_slice(&[-1f32, 1.0, -1.0, 1.0])
                .view([1, 4, 1, 1])
                .to_device(device),
            variances: index(&[0, 2]),
        }
    }

    /// [`image_features`].
    pub fn image(&self, raw: &Tensor) -> Tensor {
        let raw = raw.to_kind(Kind::Float);
        let (b, h, w) = (raw.size()[0], raw.size()[2], raw.size()[3]);
        let height = raw.narrow(1, 0, 1) / 255.0;
        let masks = raw
            .narrow(1, 1, 1)
            .eq_tensor(&self.classes)
            .to_kind(Kind::Float);
        Tensor::cat(&[height, masks, self.grid.expand([b, 2, h, w], false)], 1)
    }

    /// [`object_cloud`].
    pub fn cloud(&self, features: &Tensor, edges: bool) -> Tensor {
        let (b, h, w) = (features.size()[0], features.size()[2], features.size()[3]);
        let per_channel = |t: &Tensor| t.sum_dim_intlist([2i64, 3].as_slice(), false, Kind::Float);
        let mask = features.narrow(1, 1, 1);
        let count = mask.sum_dim_intlist([1i64, 2, 3].as_slice(), false, Kind::Float);
        let n = (&count + 1e-6).unsqueeze(1);
        let values = features.index_select(1, &self.values);
        let means = per_channel(&(&mask * &values)) / &n;
        let centred = &values - means.view([b, 3, 1, 1]);
        let products = centred.index_select(1, &self.left) * centred.index_select(1, &self.right);
        let moments = per_channel(&(&mask * products)) / &n;
        // The top height, then x, y and their negations shifted by 2 (positive on the object,
        // 0 off it): [h, −x, x, −y, y].
        let coords = features.index_select(1, &self.coords) * &self.signs + 2.0;
        let extremes = (&mask * Tensor::cat(&[features.narrow(1, 0, 1), coords], 1))
            .amax([2i64, 3].as_slice(), false);
        let area = (&count * (CLOUD_MOMENT_SCALE / (h * w) as f64)).unsqueeze(1);
        let mut out = vec![
            area,
            means.shallow_clone(),
            extremes.narrow(1, 0, 1),
            &moments * CLOUD_MOMENT_SCALE,
        ];
        if edges {
            let seen = count.gt(0.0).to_kind(Kind::Float).unsqueeze(1);
            // The mean ∓ √3 σ along x, then y: [x−, x+, y−, y+].
            let spread = (moments.index_select(1, &self.variances) * 3.0 + 1e-12).sqrt();
            let centre = means.narrow(1, 0, 2);
            let ends = Tensor::stack(&[&centre - &spread, &centre + &spread], 2).view([b, 4]);
            // The shift and the negation undone: [least x, most x, least y, most y].
            let outermost = (extremes.narrow(1, 1, 4) - 2.0) * self.signs.view([1, 4]);
            out.push(ends * &seen);
            out.push(outermost * &seen);
        }
        Tensor::cat(&out, 1)
    }
}

/// Conv stem: one camera image to patch tokens with a learned positional embedding, plus
/// one keypoint token: a spatial soft-argmax of every mid-level feature map (its expected
/// image position), which hands the transformer where things are, not only what they are.
#[derive(Debug)]
pub struct ImageStem {
    pub(crate) conv1: nn::Conv2D,
    pub(crate) conv2: nn::Conv2D,
    pub(crate) conv3: nn::Conv2D,
    pub(crate) pos: Tensor,
    pub(crate) keypoints: nn::Linear,
    pub(crate) cloud: nn::Linear,
    /// Per-channel sharpness of the soft-argmax; starts high so that positions carry signal
    /// from the first step (a near-uniform softmax would put every keypoint at the centre).
    pub(crate) keypoint_scale: Tensor,
    /// Whether the cloud token carries the object's edges.
    pub(crate) edges: bool,
    pub(crate) fixed: FixedFeatures,
    /// The soft-argmax's positions on the mid-level maps.
    pub(crate) soft_grid: Tensor,
    /// Whether the convolutions run on channels-last images (see
    /// [`Backbone::set_channels_last`](crate::Backbone::set_channels_last)).
    pub(crate) channels_last: bool,
}

/// `x` `[B, C, H, W]` with the same values laid out channels-last (tch has no memory-format
/// call; a permuted contiguous copy, permuted back, is that layout, and oneDNN's
/// convolutions follow their input's).
fn to_channels_last(x: &Tensor) -> Tensor {
    x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// The patch tokens `[B, P, D]` of `conv`, whose stride is its kernel's size (no padding),
/// on channels-last maps `x` `[B, C, H, W]`, as one matrix product over the patches: the
/// same function as the convolution and its tokens' flatten, rounded differently, and in
/// training (forward and backward, one thread, batch 32) about 3 ms against 4.3–5.4 ms of
/// oneDNN's convolution (`docs/experiments.md`). Patches cut the maps row by row, as the
/// convolution's outputs are flattened.
fn patches_of(x: &Tensor, conv: &nn::Conv2D) -> Tensor {
    let (b, c, h, w) = x.size4().expect("[B, C, H, W]");
    let (d, k) = (conv.ws.size()[0], conv.ws.size()[2]);
    let (gh, gw) = (h / k, w / k);
    // [B, H, W, C] is the maps' memory order, so this permute is free; the convolution
    // leaves the last rows and columns that make no whole patch, and so does the narrow.
    let patches = x
        .permute([0, 2, 3, 1])
        .narrow(1, 0, gh * k)
        .narrow(2, 0, gw * k)
        .reshape([b, gh, k, gw, k, c])
        .permute([0, 1, 3, 2, 4, 5])
        .reshape([b * gh * gw, k * k * c]);
    let weights = conv.ws.permute([0, 2, 3, 1]).reshape([d, k * k * c]);
    patches
        .linear(&weights, conv.bs.as_ref())
        .view([b, gh * gw, d])
}

/// Spatial soft-argmax: `[B, C, H, W]` feature maps → `[B, 2C]` expected (x, y) in [-1, 1].
pub fn spatial_soft_argmax(x: &Tensor) -> Tensor {
    let (_, _, h, w) = x.size4().expect("[B, C, H, W]");
    spatial_soft_argmax_on(x, &soft_argmax_grid(h, w, x.device()))
}

/// `[2, H·W]`: the x, then the y, of each position of an `H × W` map, in [-1, 1].
fn soft_argmax_grid(h: i64, w: i64, device: tch::Device) -> Tensor {
    let opts = (Kind::Float, device);
    let xs = Tensor::linspace(-1.0, 1.0, w, opts)
        .view([1, w])
        .expand([h, w], false)
        .reshape([h * w]);
    let ys = Tensor::linspace(-1.0, 1.0, h, opts)
        .view([h, 1])
        .expand([h, w], false)
        .reshape([h * w]);
    Tensor::stack(&[xs, ys], 0)
}

/// [`spatial_soft_argmax`] with its grid made once: both coordinates in one reduction.
fn spatial_soft_argmax_on(x: &Tensor, grid: &Tensor) -> Tensor {
    let (b, c, h, w) = x.size4().expect("[B, C, H, W]");
    let p = x.view([b, c, h * w]).softmax(-1, Kind::Float);
    (p.unsqueeze(2) * grid)
        .sum_dim_intlist(-1, false, Kind::Float)
        .transpose(1, 2)
        .reshape([b, 2 * c])
}

impl ImageStem {
    pub fn new(p: nn::Path, cfg: &ModelConfig) -> ImageStem {
        let [c1, c2] = cfg.stem_channels;
        let conv = |s, pad| nn::ConvConfig {
            stride: s,
            padding: pad,
            ..Default::default()
        };
        ImageStem {
            conv1: nn::conv2d(&p / "conv1", 6, c1, 5, conv(2, 2)),
            conv2: nn::conv2d(&p / "conv2", c1, c2, 3, conv(2, 1)),
            conv3: nn::conv2d(&p / "conv3", c2, cfg.dim, 3, conv(3, 0)),
            pos: p.var(
                "pos",
                &[cfg.patches(), cfg.dim],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            keypoints: nn::linear(&p / "keypoints", 2 * c2, cfg.dim, Default::default()),
            cloud: nn::linear(
                &p / "cloud",
                cfg.cloud_features(),
                cfg.dim,
                Default::default(),
            ),
            edges: cfg.cloud_edges,
            fixed: FixedFeatures::new(cfg.image_height, cfg.image_width, p.device()),
            soft_grid: {
                let (h, w) = cfg.mid_grid();
                soft_argmax_grid(h, w, p.device())
            },
            keypoint_scale: p.var("keypoint_scale", &[1, c2, 1, 1], nn::Init::Const(10.0)),
            channels_last: false,
        }
    }

    /// `[B, 2, H, W]` raw image → `[B, P + 2, D]`: patch tokens, the keypoint token, the
    /// object-cloud token.
    pub fn forward(&self, raw: &Tensor) -> Tensor {
        let features = self.fixed.image(raw);
        let x = if self.channels_last {
            self.conv1.forward(&to_channels_last(&features))
        } else {
            self.conv1.forward(&features)
        }
        .relu();
        let mid = self.conv2.forward(&x);
        let keypoints = self
            .keypoints
            .forward(&spatial_soft_argmax_on(
                &(&mid * &self.keypoint_scale),
                &self.soft_grid,
            ))
            .unsqueeze(1);
        let patches = if self.channels_last {
            patches_of(&mid.relu(), &self.conv3)
        } else {
            self.conv3
                .forward(&mid.relu())
                .flatten(2, 3)
                .transpose(1, 2)
        } + &self.pos;
        let cloud = self
            .cloud
            .forward(&self.fixed.cloud(&features, self.edges))
            .unsqueeze(1);
        Tensor::cat(&[patches, keypoints, cloud], 1)
    }
}

/// Multi-head self-attention with an additive mask.
#[derive(Debug)]
pub struct Attention {
    pub(crate) qkv: nn::Linear,
    pub(crate) proj: nn::Linear,
    pub(crate) heads: i64,
}

impl Attention {
    pub fn new(p: nn::Path, dim: i64, heads: i64) -> Attention {
        Attention {
            qkv: nn::linear(&p / "qkv", dim, 3 * dim, Default::default()),
            proj: nn::linear(&p / "proj", dim, dim, Default::default()),
            heads,
        }
    }

    /// `x` `[B, T, D]`, `mask` `[T, T]` (0 where allowed, −∞ where not).
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Tensor {
        let (b, t, d) = x.size3().expect("[B, T, D]");
        let dh = d / self.heads;
        let qkv = self
            .qkv
            .forward(x)
            .view([b, t, 3, self.heads, dh])
            .permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let att = q.matmul(&k.transpose(-2, -1)) * (1.0 / (dh as f64).sqrt()) + mask;
        let out = att.softmax(-1, Kind::Float).matmul(&v);
        self.proj.forward(&out.transpose(1, 2).reshape([b, t, d]))
    }
}

/// Pre-LayerNorm transformer block.
#[derive(Debug)]
pub struct Block {
    pub(crate) ln1: nn::LayerNorm,
    pub(crate) attn: Attention,
    pub(crate) ln2: nn::LayerNorm,
    pub(crate) fc1: nn::Linear,
    pub(crate) fc2: nn::Linear,
}

impl Block {
    pub fn new(p: nn::Path, cfg: &ModelConfig) -> Block {
        let (d, hidden) = (cfg.dim, cfg.dim * cfg.mlp_ratio);
        Block {
            ln1: nn::layer_norm(&p / "ln1", vec![d], Default::default()),
            attn: Attention::new(&p / "attn", d, cfg.heads),
            ln2: nn::layer_norm(&p / "ln2", vec![d], Default::default()),
            fc1: nn::linear(&p / "fc1", d, hidden, Default::default()),
            fc2: nn::linear(&p / "fc2", hidden, d, Default::default()),
        }
    }

    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Tensor {
        let x = x + self.attn.forward(&self.ln1.forward(x), mask);
        let h = self
            .fc2
            .forward(&self.fc1.forward(&self.ln2.forward(&x)).gelu("none"));
        x + h
    }
}

/// The block-wise attention mask of the token layout `[task | observation | readout]`:
/// task tokens see task tokens; observation tokens see task and observation tokens;
/// readout tokens see everything; nothing but a readout sees a readout.
pub fn blockwise_mask(task: i64, obs: i64, readout: i64) -> Tensor {
    let t = task + obs + readout;
    let mut m = vec![f32::NEG_INFINITY; (t * t) as usize];
    for i in 0..t {
        let visible = if i < task {
            task
        } else if i < task + obs {
            task + obs
        } else {
            t
        };
        for j in 0..visible {
            m[(i * t + j) as usize] = 0.0;
        }
    }
    Tensor::from_slice(&m).view([t, t])
}

/// Multi-head attention pooling: a learned probe attends over the readout tokens.
#[derive(Debug)]
pub struct AttentionPool {
    pub(crate) probe: Tensor,
    pub(crate) q: nn::Linear,
    pub(crate) kv: nn::Linear,
    pub(crate) proj: nn::Linear,
    pub(crate) ln: nn::LayerNorm,
    pub(crate) heads: i64,
}

impl AttentionPool {
    pub fn new(p: nn::Path, dim: i64, heads: i64) -> AttentionPool {
        AttentionPool {
            probe: p.var(
                "probe",
                &[1, 1, dim],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            q: nn::linear(&p / "q", dim, dim, Default::default()),
            kv: nn::linear(&p / "kv", dim, 2 * dim, Default::default()),
            proj: nn::linear(&p / "proj", dim, dim, Default::default()),
            ln: nn::layer_norm(&p / "ln", vec![dim], Default::default()),
            heads,
        }
    }

    /// `[B, R, D]` → `[B, D]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let (b, r, d) = x.size3().expect("[B, R, D]");
        let dh = d / self.heads;
        let q = self
            .q
            .forward(&self.probe.expand([b, 1, d], false))
            .view([b, 1, self.heads, dh])
            .transpose(1, 2);
        let kv = self
            .kv
            .forward(x)
            .view([b, r, 2, self.heads, dh])
            .permute([2, 0, 3, 1, 4]);
        let (k, v) = (kv.get(0), kv.get(1));
        let att =
            (q.matmul(&k.transpose(-2, -1)) * (1.0 / (dh as f64).sqrt())).softmax(-1, Kind::Float);
        let out = att.matmul(&v).transpose(1, 2).reshape([b, d]);
        self.ln.forward(&self.proj.forward(&out))
    }
}
