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
use crate::layers::{Block, ImageStem};
use crate::model::{Backbone, Observation};

mod heads;

pub use self::heads::NativeModel;

/// A tensor's values, row-major.
fn values(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_kind(Kind::Float).contiguous().view([-1]);
    Vec::<f32>::try_from(&t).expect("a float tensor")
}

/// `a · b`, summed in 16 lanes so that it vectorises.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in ca.zip(cb) {
        for i in 0..16 {
            lanes[i] += a[i] * b[i];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// `y[m, n] = x[m, k] · w[n, k]ᵀ + b[n]` (a linear layer's weights as libtorch keeps them).
fn linear(x: &[f32], m: usize, w: &Linear, y: &mut Vec<f32>) {
    let (k, n) = (w.inputs, w.outputs);
    debug_assert_eq!(x.len(), m * k);
    y.clear();
    if m == 1 {
        // One row: a dot product per output, reading the weights once and in order
        // (a matrix product would copy them into its packed layout first).
        y.extend(
            w.weight
                .chunks_exact(k)
                .zip(&w.bias)
                .map(|(row, b)| dot(row, x) + b),
        );
        return;
    }
    for _ in 0..m {
        y.extend_from_slice(&w.bias);
    }
    // SAFETY: the slices hold m·k, n·k and m·n values with the strides given.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            x.as_ptr(),
            k as isize,
            1,
            w.weight.as_ptr(),
            1,
            k as isize,
            1.0,
            y.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

#[derive(Debug, Clone)]
struct Linear {
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
    outputs: usize,
}

/// A layer's weights `[out, ...]` and its bias (zeros where it has none), row-major.
fn weight_and_bias(ws: &Tensor, bs: &Option<Tensor>) -> (Vec<f32>, Vec<f32>) {
    let outputs = ws.size()[0] as usize;
    let bias = bs.as_ref().map_or_else(|| vec![0.0; outputs], values);
    (values(ws), bias)
}

impl Linear {
    fn of(l: &tch::nn::Linear) -> Linear {
        let size = l.ws.size();
        let (weight, bias) = weight_and_bias(&l.ws, &l.bs);
        Linear {
            weight,
            bias,
            inputs: size[1] as usize,
            outputs: size[0] as usize,
        }
    }
}

#[derive(Debug, Clone)]
struct Conv {
    /// `[out, in·k·k]`.
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
    outputs: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl Conv {
    fn of(c: &tch::nn::Conv2D, stride: usize, padding: usize) -> Conv {
        let size = c.ws.size();
        let (weight, bias) = weight_and_bias(&c.ws, &c.bs);
        Conv {
            weight,
            bias,
            inputs: size[1] as usize,
            outputs: size[0] as usize,
            kernel: size[2] as usize,
            stride,
            padding,
        }
    }

    fn out_size(&self, n: usize) -> usize {
        (n + 2 * self.padding - self.kernel) / self.stride + 1
    }

    /// `x` `[in, h, w]` → `[out, ho, wo]`, by unfolding the input (`col`) and one product.
    fn forward(&self, x: &[f32], h: usize, w: usize, col: &mut Vec<f32>, y: &mut Vec<f32>) {
        let (k, s, p) = (self.kernel, self.stride, self.padding);
        let (ho, wo) = (self.out_size(h), self.out_size(w));
        let rows = self.inputs * k * k;
        col.clear();
        col.resize(rows * ho * wo, 0.0);
        // The output columns whose input column lies inside the image, for each kernel column.
        let inside = |kx: usize| {
            let first = (p.saturating_sub(kx)).div_ceil(s);
            let last = (w + p - kx).saturating_sub(1) / s; // ix = ox·s + kx − p ≤ w − 1
            (first, (last + 1).min(wo))
        };
        for c in 0..self.inputs {
            for ky in 0..k {
                for kx in 0..k {
                    let (first, end) = inside(kx);
                    let row = &mut col[((c * k + ky) * k + kx) * ho * wo..][..ho * wo];
                    for oy in 0..ho {
                        let iy = (oy * s + ky) as isize - p as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        let src = &x[(c * h + iy as usize) * w..][..w];
                        let dst = &mut row[oy * wo..][..wo];
                        for ox in first..end {
                            dst[ox] = src[ox * s + kx - p];
                        }
                    }
                }
            }
        }
        y.clear();
        for &b in &self.bias {
            y.extend(std::iter::repeat_n(b, ho * wo));
        }
        // SAFETY: weight [out, rows], col [rows, ho·wo], y [out, ho·wo], row-major.
        unsafe {
            matrixmultiply::sgemm(
                self.outputs,
                rows,
                ho * wo,
                1.0,
                self.weight.as_ptr(),
                rows as isize,
                1,
                col.as_ptr(),
                (ho * wo) as isize,
                1,
                1.0,
                y.as_mut_ptr(),
                (ho * wo) as isize,
                1,
            );
        }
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
        let d = self.weight.len();
        y.clear();
        for row in x.chunks_exact(d) {
            let mean = row.iter().sum::<f32>() / d as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
            let inv = 1.0 / (var + 1e-5).sqrt();
            y.extend(
                row.iter()
                    .zip(self.weight.iter().zip(&self.bias))
                    .map(|(v, (g, b))| (v - mean) * inv * g + b),
            );
        }
    }
}

#[derive(Debug, Clone)]
struct Stem {
    conv1: Conv,
    conv2: Conv,
    conv3: Conv,
    /// `[P, D]`.
    pos: Vec<f32>,
    keypoints: Linear,
    cloud: Linear,
    keypoint_scale: Vec<f32>,
    edges: bool,
    /// The stem input's x and y channels `[2, H, W]`, and the mid-level maps' x (per
    /// column) and y (per row): fixed by the image size, made once.
    coords: Vec<f32>,
    mid_xs: Vec<f32>,
    mid_ys: Vec<f32>,
}

/// Scratch buffers a forward pass reuses.
#[derive(Debug, Default)]
struct Scratch {
    features: Vec<f32>,
    col: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
}

/// `linspace(-1, 1, n)`'s `i`-th value.
fn grid(i: usize, n: usize) -> f32 {
    if n == 1 {
        return -1.0;
    }
    let step = 2.0 / (n - 1) as f32;
    if i < n / 2 {
        -1.0 + step * i as f32
    } else {
        1.0 - step * (n - 1 - i) as f32
    }
}

impl Stem {
    fn of(s: &ImageStem, cfg: &ModelConfig) -> Stem {
        let linspace =
            |n: i64| -> Vec<f32> { (0..n as usize).map(|i| grid(i, n as usize)).collect() };
        let (h, w) = (cfg.image_height as usize, cfg.image_width as usize);
        let (xs, ys) = (linspace(cfg.image_width), linspace(cfg.image_height));
        let mut coords: Vec<f32> = (0..h).flat_map(|_| xs.iter().copied()).collect();
        coords.extend(ys.iter().flat_map(|&y| std::iter::repeat_n(y, w)));
        let (mid_h, mid_w) = cfg.mid_grid();
        Stem {
            coords,
            mid_xs: linspace(mid_w),
            mid_ys: linspace(mid_h),
            conv1: Conv::of(&s.conv1, 2, 2),
            conv2: Conv::of(&s.conv2, 2, 1),
            conv3: Conv::of(&s.conv3, 3, 0),
            pos: values(&s.pos),
            keypoints: Linear::of(&s.keypoints),
            cloud: Linear::of(&s.cloud),
            keypoint_scale: values(&s.keypoint_scale),
            edges: s.edges,
        }
    }

    /// One raw image `[2, h, w]` (height, class id) → its `P + 2` tokens, appended to `out`.
    fn forward(&self, raw: &[u8], h: usize, w: usize, s: &mut Scratch, out: &mut Vec<f32>) {
        let hw = h * w;
        // The stem input: height, the object, tool and goal masks, x and y.
        let f = &mut s.features;
        f.clear();
        f.extend(raw[..hw].iter().map(|&v| v as f32 / 255.0));
        for class in [1, 2, 3] {
            f.extend(raw[hw..2 * hw].iter().map(|&v| (v == class) as u8 as f32));
        }
        f.extend_from_slice(&self.coords);
        let cloud = self.cloud_features(&s.features, h, w);

        self.conv1.forward(&s.features, h, w, &mut s.col, &mut s.a);
        s.a.iter_mut().for_each(|v| *v = v.max(0.0));
        let (h1, w1) = (self.conv1.out_size(h), self.conv1.out_size(w));
        self.conv2.forward(&s.a, h1, w1, &mut s.col, &mut s.b);
        let (h2, w2) = (self.conv2.out_size(h1), self.conv2.out_size(w1));
        // The keypoint token: each mid-level map's soft-argmax, all x then all y.
        let c2 = self.conv2.outputs;
        let mut kp = vec![0f32; 2 * c2];
        for c in 0..c2 {
            let map = &s.b[c * h2 * w2..][..h2 * w2];
            let scale = self.keypoint_scale[c];
            let most = map.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v * scale));
            let (mut sum, mut sx, mut sy) = (0f32, 0f32, 0f32);
            for i in 0..h2 {
                for j in 0..w2 {
                    let e = (map[i * w2 + j] * scale - most).exp();
                    sum += e;
                    sx += e * self.mid_xs[j];
                    sy += e * self.mid_ys[i];
                }
            }
            kp[c] = sx / sum;
            kp[c2 + c] = sy / sum;
        }
        s.b.iter_mut().for_each(|v| *v = v.max(0.0));
        self.conv3.forward(&s.b, h2, w2, &mut s.col, &mut s.c);
        // Patches: the last maps read position by position, plus their embedding.
        let (d, p) = (
            self.conv3.outputs,
            self.conv3.out_size(h2) * self.conv3.out_size(w2),
        );
        for t in 0..p {
            out.extend((0..d).map(|c| s.c[c * p + t] + self.pos[t * d + c]));
        }
        let mut token = Vec::with_capacity(d);
        linear(&kp, 1, &self.keypoints, &mut token);
        out.extend_from_slice(&token);
        linear(&cloud, 1, &self.cloud, &mut token);
        out.extend_from_slice(&token);
    }

    /// [`crate::layers::object_cloud`] of one image's stem input `[6, h, w]`.
    fn cloud_features(&self, f: &[f32], h: usize, w: usize) -> Vec<f32> {
        let hw = h * w;
        let ch = |c: usize| &f[c * hw..][..hw];
        let (height, mask, xs, ys) = (ch(0), ch(1), ch(4), ch(5));
        let count: f32 = mask.iter().sum();
        let n = count + 1e-6;
        let vals = [xs, ys, height];
        let means: Vec<f32> = vals
            .iter()
            .map(|v| mask.iter().zip(*v).map(|(m, v)| m * v).sum::<f32>() / n)
            .collect();
        let pairs = [(0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2)];
        let moments: Vec<f32> = pairs
            .iter()
            .map(|&(l, r)| {
                (0..hw)
                    .map(|i| mask[i] * ((vals[l][i] - means[l]) * (vals[r][i] - means[r])))
                    .sum::<f32>()
                    / n
            })
            .collect();
        // The top height, then −x, x, −y, y shifted by 2 (positive on the object, 0 off it).
        let mut extremes = [0f32; 5];
        for i in 0..hw {
            let m = mask[i];
            let row = [
                height[i],
                -xs[i] + 2.0,
                xs[i] + 2.0,
                -ys[i] + 2.0,
                ys[i] + 2.0,
            ];
            for (e, v) in extremes.iter_mut().zip(row) {
                *e = e.max(m * v);
            }
        }
        let mut out = vec![count * (10.0 / hw as f32)];
        out.extend_from_slice(&means);
        out.push(extremes[0]);
        out.extend(moments.iter().map(|m| m * 10.0));
        if self.edges {
            let seen = (count > 0.0) as u8 as f32;
            for (axis, var) in [(0, moments[0]), (1, moments[2])] {
                let spread = (var * 3.0 + 1e-12).sqrt();
                out.push((means[axis] - spread) * seen);
                out.push((means[axis] + spread) * seen);
            }
            let signs = [-1.0, 1.0, -1.0, 1.0];
            for (e, sign) in extremes[1..].iter().zip(signs) {
                out.push((e - 2.0) * sign * seen);
            }
        }
        out
    }
}

/// GELU, `x Φ(x)`, with the error function to 1.5e-7 (Abramowitz and Stegun 7.1.26), a
/// fifth of what `erff` costs.
fn gelu(x: f32) -> f32 {
    let z = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_7 + t * (-1.453_152_1 + t * 1.061_405_4))));
    let erf = 1.0 - poly * (-z * z).exp();
    0.5 * x * (1.0 + erf.copysign(x))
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
        linear(&s.a, rows, &self.qkv, &mut s.b);
        let scale = 1.0 / (dh as f32).sqrt();
        s.c.clear();
        s.c.resize(rows * d, 0.0);
        let mut att = vec![0f32; t * t];
        for sample in 0..samples {
            let (qkv, out) = (sample * t * 3 * d, sample * t * d);
            for hd in 0..heads {
                let (q, k, v) = (qkv + hd * dh, qkv + d + hd * dh, qkv + 2 * d + hd * dh);
                // SAFETY: q, k and v are [t, dh] views of the sample's qkv [t, 3d] (row
                // stride 3d); att is [t, t]; the head's output a [t, dh] view of the
                // sample's c [t, d] (row stride d).
                unsafe {
                    matrixmultiply::sgemm(
                        t,
                        dh,
                        t,
                        scale,
                        s.b.as_ptr().add(q),
                        3 * d as isize,
                        1,
                        s.b.as_ptr().add(k),
                        1,
                        3 * d as isize,
                        0.0,
                        att.as_mut_ptr(),
                        t as isize,
                        1,
                    );
                }
                // Each row's softmax over the tokens it may see; the others weigh nothing.
                for (i, row) in att.chunks_exact_mut(t).enumerate() {
                    let keys = visible[i];
                    let most = row[..keys].iter().fold(f32::NEG_INFINITY, |m, &a| m.max(a));
                    let mut sum = 0.0;
                    for a in &mut row[..keys] {
                        *a = (*a - most).exp();
                        sum += *a;
                    }
                    let inv = 1.0 / sum;
                    row[..keys].iter_mut().for_each(|a| *a *= inv);
                    row[keys..].iter_mut().for_each(|a| *a = 0.0);
                }
                unsafe {
                    matrixmultiply::sgemm(
                        t,
                        t,
                        dh,
                        1.0,
                        att.as_ptr(),
                        t as isize,
                        1,
                        s.b.as_ptr().add(v),
                        3 * d as isize,
                        1,
                        0.0,
                        s.c.as_mut_ptr().add(out + hd * dh),
                        d as isize,
                        1,
                    );
                }
            }
        }
        linear(&s.c, rows, &self.proj, &mut s.a);
        x.iter_mut().zip(&s.a).for_each(|(x, a)| *x += a);
        self.ln2.forward(x, &mut s.a);
        linear(&s.a, rows, &self.fc1, &mut s.b);
        s.b.iter_mut().for_each(|v| *v = gelu(*v));
        linear(&s.b, rows, &self.fc2, &mut s.a);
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
        let b = obs.proprio.size()[0] as usize;
        let bytes = |t: &Tensor| {
            Vec::<u8>::try_from(&t.to_kind(Kind::Uint8).contiguous().view([-1]))
                .expect("byte images")
        };
        let (pick, pack) = (bytes(&obs.pick), bytes(&obs.pack));
        let proprio = values(&obs.proprio);
        let goal = Vec::<i64>::try_from(&obs.goal.contiguous().view([-1])).expect("token ids");
        let (image, p, g) = (pick.len() / b, proprio.len() / b, goal.len() / b);
        let rows: Vec<Row> = (0..b)
            .map(|i| Row {
                pick: &pick[i * image..][..image],
                pack: &pack[i * image..][..image],
                proprio: &proprio[i * p..][..p],
                goal: &goal[i * g..][..g],
            })
            .collect();
        self.tokens_of(&rows)
    }

    /// Tokens per sample and their width.
    pub fn shape(&self) -> (usize, usize) {
        (self.visible.len(), self.dim)
    }

    /// Every output token of each row, `[B, T, D]` row-major. A row's tokens are the same,
    /// bit for bit, whichever rows it is computed with.
    pub fn tokens_of(&self, rows: &[Row]) -> Vec<f32> {
        let mut s = SCRATCH.lock().map(|mut p| p.pop()).ok().flatten().unwrap_or_default();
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
            self.pick.forward(&row.pick[..2 * hw], h, wd, s, &mut x);
            self.pack.forward(&row.pack[..2 * hw], h, wd, s, &mut x);
            linear(row.proprio, 1, &self.proprio, &mut y);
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

/// One sample's inputs as the host holds them: both cameras' images `[2, H, W]` (height,
/// class id), the normalised proprio and the instruction's token ids.
#[derive(Clone, Copy, Debug)]
pub struct Row<'a> {
    pub pick: &'a [u8],
    pub pack: &'a [u8],
    pub proprio: &'a [f32],
    pub goal: &'a [i64],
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
            });
            let beside = &together[i as usize * per_row..][..per_row];
            // Bit for bit: a batched evaluation must give each episode batch 1's numbers.
            assert!(
                alone.iter().zip(beside).all(|(a, b)| a.to_bits() == b.to_bits()),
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
