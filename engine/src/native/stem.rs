//! An image stem in plain Rust: the stem input, three convolutions, the keypoint token and
//! the object-cloud token (`backbone::layers::ImageStem`).
//!
//! The maps are kept channels-last (`[h·w, channels]`), so that unfolding a convolution's
//! input copies whole pixels and its product ([`Packed`]) writes the next map's layout; the
//! last map is then the patch tokens as they stand. The stem input's x and y channels are
//! the same for every image, so the first convolution's share of them is made once, at
//! load, and only height and the three masks are unfolded per image.

use multiversion::multiversion;

use super::kernels::{self, Packed};
use super::{Linear, Scratch};
use crate::config::ModelConfig;
use crate::file::CheckpointError;
use crate::weights::Weights;

#[derive(Debug, Clone)]
struct Conv {
    /// Over the patch `[ky][kx][channel]`, for the channels it reads.
    packed: Packed,
    channels: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl Conv {
    /// The convolution of `weight` `[outputs, inputs, k, k]` and bias `b`, reading only its
    /// input channels `used`, without its bias when `bias` is false.
    fn of(
        (weight, b): (&[f32], &[f32]),
        [outputs, inputs, k]: [usize; 3],
        (stride, padding): (usize, usize),
        used: std::ops::Range<usize>,
        bias: bool,
    ) -> Conv {
        let channels = used.len();
        let mut patch = Vec::with_capacity(outputs * k * k * channels);
        for o in 0..outputs {
            for ky in 0..k {
                for kx in 0..k {
                    for ch in used.clone() {
                        patch.push(weight[((o * inputs + ch) * k + ky) * k + kx]);
                    }
                }
            }
        }
        let b = if bias { b.to_vec() } else { vec![0.0; outputs] };
        Conv {
            packed: Packed::new(&patch, b, k * k * channels, outputs),
            channels,
            kernel: k,
            stride,
            padding,
        }
    }

    fn out_size(&self, n: usize) -> usize {
        (n + 2 * self.padding - self.kernel) / self.stride + 1
    }

    /// `x` `[h·w, channels]` → `[ho·wo, outputs]`, by unfolding the input (`col`) and one
    /// product.
    fn forward(&self, x: &[f32], h: usize, w: usize, col: &mut Vec<f32>, y: &mut Vec<f32>) {
        let (k, s, p, c) = (self.kernel, self.stride, self.padding, self.channels);
        let (ho, wo) = (self.out_size(h), self.out_size(w));
        let rows = k * k * c;
        col.clear();
        col.resize(ho * wo * rows, 0.0);
        for oy in 0..ho {
            for ox in 0..wo {
                let dst = &mut col[(oy * wo + ox) * rows..][..rows];
                for ky in 0..k {
                    let iy = (oy * s + ky) as isize - p as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    // The kernel columns whose input column lies inside the image.
                    let first = p.saturating_sub(ox * s);
                    let last = (w + p).saturating_sub(ox * s).min(k);
                    if first >= last {
                        continue;
                    }
                    let ix = ox * s + first - p;
                    let len = (last - first) * c;
                    let src = &x[(iy as usize * w + ix) * c..][..len];
                    dst[(ky * k + first) * c..][..len].copy_from_slice(src);
                }
            }
        }
        self.packed.forward(col, ho * wo, y);
    }
}

#[derive(Debug, Clone)]
pub(super) struct Stem {
    /// Over height and the three masks; its bias is in `conv1_fixed`.
    conv1: Conv,
    /// The first convolution's bias plus its share of the x and y channels, `[h1·w1, c1]`.
    conv1_fixed: Vec<f32>,
    conv2: Conv,
    conv3: Conv,
    /// `[P, D]`.
    pos: Vec<f32>,
    keypoints: Linear,
    cloud: Linear,
    keypoint_scale: Vec<f32>,
    edges: bool,
    /// Each pixel's x and y (row-major `[H, W]` each), and the mid-level maps' x (per
    /// column) and y (per row): fixed by the image size, made once.
    xs: Vec<f32>,
    ys: Vec<f32>,
    mid_xs: Vec<f32>,
    mid_ys: Vec<f32>,
}

/// Channels of the stem's input: height, the object, tool and goal masks, x and y.
const STEM_INPUTS: usize = 6;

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
    /// The stem `p` (`pick_stem`, `pack_stem`) of a model `cfg` describes.
    pub fn load(w: &mut Weights, p: &str, cfg: &ModelConfig) -> Result<Stem, CheckpointError> {
        let linspace =
            |n: i64| -> Vec<f32> { (0..n as usize).map(|i| grid(i, n as usize)).collect() };
        let (h, w_) = (cfg.image_height as usize, cfg.image_width as usize);
        let (col_x, row_y) = (linspace(cfg.image_width), linspace(cfg.image_height));
        let xs: Vec<f32> = (0..h).flat_map(|_| col_x.iter().copied()).collect();
        let ys: Vec<f32> = row_y
            .iter()
            .flat_map(|&y| std::iter::repeat_n(y, w_))
            .collect();
        let [c1, c2] = cfg.stem_channels.map(|c| c as usize);
        let d = cfg.dim as usize;
        let mut conv = |name: &str, shape: [usize; 3]| -> Result<_, CheckpointError> {
            let [o, i, k] = shape;
            let weight = w.take(&format!("{p}.{name}.weight"), &[o, i, k, k])?;
            let bias = w.take(&format!("{p}.{name}.bias"), &[o])?;
            Ok((weight, bias, shape))
        };
        let (w1, b1, s1) = conv("conv1", [c1, STEM_INPUTS, 5])?;
        let (w2, b2, s2) = conv("conv2", [c2, c1, 3])?;
        let (w3, b3, s3) = conv("conv3", [d, c2, 3])?;
        // The first convolution over the x and y channels alone, with its bias: the same
        // for every image.
        let fixed = Conv::of((&w1, &b1), s1, (2, 2), 4..6, true);
        let coords: Vec<f32> = xs.iter().zip(&ys).flat_map(|(&x, &y)| [x, y]).collect();
        let mut conv1_fixed = Vec::new();
        fixed.forward(&coords, h, w_, &mut Vec::new(), &mut conv1_fixed);
        let (mid_h, mid_w) = cfg.mid_grid();
        Ok(Stem {
            conv1: Conv::of((&w1, &b1), s1, (2, 2), 0..4, false),
            conv1_fixed,
            conv2: Conv::of((&w2, &b2), s2, (2, 1), 0..c1, true),
            conv3: Conv::of((&w3, &b3), s3, (3, 0), 0..c2, true),
            pos: w.take(&format!("{p}.pos"), &[cfg.patches() as usize, d])?,
            keypoints: Linear::load(w, &format!("{p}.keypoints"), 2 * c2, d)?,
            cloud: Linear::load(w, &format!("{p}.cloud"), cfg.cloud_features() as usize, d)?,
            keypoint_scale: w.take(&format!("{p}.keypoint_scale"), &[1, c2, 1, 1])?,
            edges: cfg.cloud_edges,
            xs,
            ys,
            mid_xs: linspace(mid_w),
            mid_ys: linspace(mid_h),
        })
    }

    /// One raw image `[2, h, w]` (height, class id) → its `P + 2` tokens, appended to `out`.
    pub fn forward(&self, raw: &[u8], h: usize, w: usize, s: &mut Scratch, out: &mut Vec<f32>) {
        let hw = h * w;
        let (height, class) = raw[..2 * hw].split_at(hw);
        // The stem input's varying channels, channels-last: height, object, tool and goal.
        let f = &mut s.features;
        f.clear();
        for (&v, &c) in height.iter().zip(class) {
            f.extend([
                v as f32 / 255.0,
                (c == 1) as u8 as f32,
                (c == 2) as u8 as f32,
                (c == 3) as u8 as f32,
            ]);
        }
        s.heights.clear();
        s.heights.extend(height.iter().map(|&v| v as f32 / 255.0));
        s.mask.clear();
        s.mask.extend(class.iter().map(|&c| (c == 1) as u8 as f32));
        let cloud = self.cloud_features(&s.heights, &s.mask);

        self.conv1.forward(&s.features, h, w, &mut s.col, &mut s.a);
        s.a.iter_mut()
            .zip(&self.conv1_fixed)
            .for_each(|(v, f)| *v = (*v + f).max(0.0));
        let (h1, w1) = (self.conv1.out_size(h), self.conv1.out_size(w));
        self.conv2.forward(&s.a, h1, w1, &mut s.col, &mut s.b);
        let (h2, w2) = (self.conv2.out_size(h1), self.conv2.out_size(w1));
        let c2 = self.conv2.packed.outputs;
        // The keypoint token: each mid-level map's soft-argmax, all x then all y.
        let mut kp = vec![0f32; 2 * c2];
        soft_argmax(
            &s.b,
            &self.keypoint_scale,
            &self.mid_xs,
            &self.mid_ys[..h2],
            &mut kp,
        );
        debug_assert_eq!(self.mid_xs.len(), w2);
        s.b.iter_mut().for_each(|v| *v = v.max(0.0));
        self.conv3.forward(&s.b, h2, w2, &mut s.col, &mut s.c);
        // The last maps, channels-last, are the patch tokens; plus their embedding.
        out.extend(s.c.iter().zip(&self.pos).map(|(c, p)| c + p));
        let mut token = Vec::new();
        self.keypoints.forward(&kp, 1, &mut token);
        out.extend_from_slice(&token);
        self.cloud.forward(&cloud, 1, &mut token);
        out.extend_from_slice(&token);
    }

    /// `backbone::layers::object_cloud` of one image, from its height and object mask.
    fn cloud_features(&self, height: &[f32], mask: &[f32]) -> Vec<f32> {
        let hw = height.len();
        let (count, means, moments, extremes) = cloud_moments(mask, height, &self.xs, &self.ys);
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

/// Lanes of the cloud's sums (a fixed order: the same image gives the same bits).
const LANES: usize = 16;

/// `f(i)` summed over `0..n` in [`LANES`] lanes.
#[inline(always)]
fn lane_sum(n: usize, f: impl Fn(usize) -> f32) -> f32 {
    let mut lanes = [0f32; LANES];
    let whole = n - n % LANES;
    for base in (0..whole).step_by(LANES) {
        for (j, lane) in lanes.iter_mut().enumerate() {
            *lane += f(base + j);
        }
    }
    let tail: f32 = (whole..n).map(&f).sum();
    lanes.iter().sum::<f32>() + tail
}

/// The object's pixel count, the means of (x, y, height) over its pixels, their second
/// moments xx, xy, yy, xh, yh, hh (centred), and the extremes [h, 2−x, 2+x, 2−y, 2+y] (0
/// where no pixel is the object's).
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512dq+avx2+fma",
    "x86_64+avx2+fma"
))]
fn cloud_moments(
    mask: &[f32],
    height: &[f32],
    xs: &[f32],
    ys: &[f32],
) -> (f32, [f32; 3], [f32; 6], [f32; 5]) {
    let hw = mask.len();
    let (mask, height, xs, ys) = (&mask[..hw], &height[..hw], &xs[..hw], &ys[..hw]);
    let count = lane_sum(hw, |i| mask[i]);
    let n = count + 1e-6;
    let vals = [xs, ys, height];
    let means = vals.map(|v| lane_sum(hw, |i| mask[i] * v[i]) / n);
    let pairs = [(0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2)];
    let moments = pairs.map(|(l, r)| {
        let (a, b, ma, mb) = (vals[l], vals[r], means[l], means[r]);
        lane_sum(hw, |i| mask[i] * ((a[i] - ma) * (b[i] - mb))) / n
    });
    let mut extremes = [0f32; 5];
    let mut lanes = [[0f32; LANES]; 5];
    let whole = hw - hw % LANES;
    let row = |i: usize| {
        [
            height[i],
            -xs[i] + 2.0,
            xs[i] + 2.0,
            -ys[i] + 2.0,
            ys[i] + 2.0,
        ]
    };
    for base in (0..whole).step_by(LANES) {
        for j in 0..LANES {
            let (m, v) = (mask[base + j], row(base + j));
            for (lane, v) in lanes.iter_mut().zip(v) {
                lane[j] = lane[j].max(m * v);
            }
        }
    }
    for (i, &m) in (whole..hw).zip(&mask[whole..hw]) {
        for (e, v) in extremes.iter_mut().zip(row(i)) {
            *e = e.max(m * v);
        }
    }
    for (e, lane) in extremes.iter_mut().zip(&lanes) {
        *e = lane.iter().fold(*e, |a, &b| a.max(b));
    }
    (count, means, moments, extremes)
}

/// Each channel's soft-argmax over a map `[h·w, c]` (channels-last) scaled by `scale[c]`:
/// `kp[c]` its expected x, `kp[c + C]` its expected y.
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512dq+avx2+fma",
    "x86_64+avx2+fma"
))]
fn soft_argmax(map: &[f32], scale: &[f32], xs: &[f32], ys: &[f32], kp: &mut [f32]) {
    let c = scale.len();
    let w = xs.len();
    let mut most = vec![f32::NEG_INFINITY; c];
    for px in map.chunks_exact(c) {
        for ((m, &v), &s) in most.iter_mut().zip(px).zip(scale) {
            *m = m.max(v * s);
        }
    }
    let (mut sum, mut sx, mut sy) = (vec![0f32; c], vec![0f32; c], vec![0f32; c]);
    for (i, px) in map.chunks_exact(c).enumerate() {
        let (x, y) = (xs[i % w], ys[i / w]);
        for ch in 0..c {
            let e = kernels::exp(px[ch] * scale[ch] - most[ch]);
            sum[ch] += e;
            sx[ch] += e * x;
            sy[ch] += e * y;
        }
    }
    for ch in 0..c {
        kp[ch] = sx[ch] / sum[ch];
        kp[c + ch] = sy[ch] / sum[ch];
    }
}
