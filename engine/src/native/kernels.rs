//! The native forward's arithmetic: a linear layer over packed weights, and the
//! element-wise loops (exp, GELU, LayerNorm, softmax). Each is compiled for AVX-512 and for
//! AVX2 with FMA beside the baseline, and the best the CPU has is picked at run time.
//!
//! Every output row is computed from its own input row alone, in an order that does not
//! depend on how many rows there are: a sample's numbers are then the same, bit for bit,
//! whichever samples share its pass.

use multiversion::multiversion;

/// Outputs per weight panel.
const PANEL: usize = 16;
/// A linear layer `y = x·Wᵀ + b` with its weights packed in panels of [`PANEL`] outputs,
/// each `[inputs][PANEL]` (zeros past the last output), so that the kernel reads them in
/// order, once per block of rows.
#[derive(Debug, Clone)]
pub(super) struct Packed {
    panels: Vec<f32>,
    pub bias: Vec<f32>,
    pub inputs: usize,
    pub outputs: usize,
}

impl Packed {
    /// From weights `[outputs, inputs]`, row-major (as libtorch keeps a linear layer's).
    pub fn new(weight: &[f32], bias: Vec<f32>, inputs: usize, outputs: usize) -> Packed {
        assert_eq!(weight.len(), inputs * outputs);
        assert_eq!(bias.len(), outputs);
        let mut panels = Vec::new();
        pack(&mut panels, inputs, outputs, |o, i| weight[o * inputs + i]);
        Packed {
            panels,
            bias,
            inputs,
            outputs,
        }
    }

    /// `y[m, outputs] = x[m, inputs]·Wᵀ + b`, replacing `y`'s contents.
    pub fn forward(&self, x: &[f32], m: usize, y: &mut Vec<f32>) {
        debug_assert_eq!(x.len(), m * self.inputs);
        y.clear();
        y.resize(m * self.outputs, 0.0);
        gemm(x, self.inputs, &self.panels, &self.bias, self.outputs, y);
    }
}

/// The kernel of [`Packed::forward`]: each output is its bias plus the products summed in
/// input order by fused multiply-adds, a block of rows at a time and then one at a time
/// (the same arithmetic either way). The block is 8 rows with AVX-512 (eight chains of
/// 16-lane multiply-adds in flight) and 4 otherwise (eight of 8 lanes).
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512dq+avx2+fma",
    "x86_64+avx2+fma"
))]
fn gemm(x: &[f32], k: usize, panels: &[f32], bias: &[f32], n: usize, y: &mut [f32]) {
    const WIDE: bool = multiversion::target::selected_target!().supports_feature_str("avx512f");
    if WIDE {
        gemm_rows::<8>(x, k, panels, bias, n, y);
    } else {
        gemm_rows::<4>(x, k, panels, bias, n, y);
    }
}

// Indexed loops over the R × 16 accumulator keep it in registers; the iterator form
// clippy suggests made a batch-16 pass 6.1 -> 9.6 ms (measured).
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn gemm_rows<const R: usize>(
    x: &[f32],
    k: usize,
    panels: &[f32],
    bias: &[f32],
    n: usize,
    y: &mut [f32],
) {
    let m = y.len() / n;
    let block = m - m % R;
    let count = panels.len() / (k * PANEL);
    for (p, w) in panels.chunks_exact(k * PANEL).enumerate() {
        let first = p * PANEL;
        let width = (n - first).min(PANEL);
        let b = &bias[first..first + width];
        for r in (0..block).step_by(R) {
            let mut acc = [[0f32; PANEL]; R];
            let rows = &x[r * k..][..R * k];
            for (kk, wk) in w.chunks_exact(PANEL).enumerate() {
                let wk: &[f32; PANEL] = wk.try_into().expect("a whole panel");
                for i in 0..R {
                    // SAFETY: kk < k (w holds k panel rows) and rows holds R rows of k.
                    let a = unsafe { *rows.get_unchecked(i * k + kk) };
                    for j in 0..PANEL {
                        acc[i][j] = a.mul_add(wk[j], acc[i][j]);
                    }
                }
            }
            for (i, acc) in acc.iter().enumerate() {
                let out = &mut y[(r + i) * n + first..][..width];
                for j in 0..width {
                    out[j] = acc[j] + b[j];
                }
            }
        }
    }
    // The rows left over, one at a time, four panels abreast (four chains in flight).
    for r in block..m {
        let row = &x[r * k..][..k];
        for group in (0..count).step_by(4) {
            let panels_here = (count - group).min(4);
            let mut acc = [[0f32; PANEL]; 4];
            let w = &panels[group * k * PANEL..][..panels_here * k * PANEL];
            if panels_here == 4 {
                for (kk, &a) in row.iter().enumerate() {
                    for (g, acc) in acc.iter_mut().enumerate() {
                        // SAFETY: four whole panels of k rows each.
                        let wk = unsafe {
                            w.get_unchecked((g * k + kk) * PANEL..(g * k + kk + 1) * PANEL)
                        };
                        for j in 0..PANEL {
                            acc[j] = a.mul_add(wk[j], acc[j]);
                        }
                    }
                }
            } else {
                for (g, acc) in acc.iter_mut().take(panels_here).enumerate() {
                    for (&a, wk) in row
                        .iter()
                        .zip(w[g * k * PANEL..][..k * PANEL].chunks_exact(PANEL))
                    {
                        for j in 0..PANEL {
                            acc[j] = a.mul_add(wk[j], acc[j]);
                        }
                    }
                }
            }
            for (g, acc) in acc.iter().take(panels_here).enumerate() {
                let first = (group + g) * PANEL;
                let width = (n - first).min(PANEL);
                let out = &mut y[r * n + first..][..width];
                for j in 0..width {
                    out[j] = acc[j] + bias[first + j];
                }
            }
        }
    }
}

/// `eˣ` to about 2 ulp, in operations that vectorise: `2ⁿ · p(r)` with `x = n ln 2 + r`.
#[inline(always)]
pub(super) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest by adding and taking away 1.5·2²³.
    const SHIFTER: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x.mul_add(LOG2E, SHIFTER);
    let n = t - SHIFTER;
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, x));
    let p = 1.987_569_1e-4f32
        .mul_add(r, 1.398_199_9e-3)
        .mul_add(r, 8.333_452e-3)
        .mul_add(r, 4.166_579_6e-2)
        .mul_add(r, 0.166_666_65)
        .mul_add(r, 0.5);
    let p = (p * r).mul_add(r, r) + 1.0;
    // n, an integer in [-126, 127] here, sits in t's low mantissa bits: moved into the
    // exponent it gives 2ⁿ (integer operations that vectorise, where a cast would not).
    let bits = t
        .to_bits()
        .wrapping_sub(SHIFTER.to_bits())
        .wrapping_add(127);
    let scale = f32::from_bits(bits << 23);
    p * scale
}

/// GELU, `x Φ(x)`, with the error function to 1.5e-7 (Abramowitz and Stegun 7.1.26).
#[inline(always)]
pub(super) fn gelu(x: f32) -> f32 {
    let z = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / 0.327_591_1f32.mul_add(z, 1.0);
    let poly = t * 1.061_405_4f32
        .mul_add(t, -1.453_152_1)
        .mul_add(t, 1.421_413_7)
        .mul_add(t, -0.284_496_74)
        .mul_add(t, 0.254_829_6);
    let erf = 1.0 - poly * exp(-z * z);
    0.5 * x * (1.0 + erf.copysign(x))
}

/// [`gelu`] of each value, in place.
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512dq+avx2+fma",
    "x86_64+avx2+fma"
))]
pub(super) fn gelu_all(v: &mut [f32]) {
    for x in v {
        *x = gelu(*x);
    }
}

/// `1 / (1 + e⁻ˣ)` of each value, in place.
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512dq+avx2+fma",
    "x86_64+avx2+fma"
))]
pub(super) fn sigmoid_all(v: &mut [f32]) {
    for x in v {
        *x = 1.0 / (1.0 + exp(-*x));
    }
}

/// The softmax of `v`'s values, in place.
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512dq+avx2+fma",
    "x86_64+avx2+fma"
))]
pub(super) fn softmax(v: &mut [f32]) {
    let most = max(v);
    for a in v.iter_mut() {
        *a = exp(*a - most);
    }
    let inv = 1.0 / sum(v);
    v.iter_mut().for_each(|a| *a *= inv);
}

/// Lanes of the reductions: sums and maxima are taken 16 values abreast (a fixed order,
/// so the same inputs give the same bits), which the compiler can vectorise where one
/// running total would have to stay a scalar chain.
const LANES: usize = 16;

/// `v`'s sum, in [`LANES`] lanes.
#[inline(always)]
pub(super) fn sum(v: &[f32]) -> f32 {
    let mut lanes = [0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for i in 0..LANES {
            lanes[i] += c[i];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// `v`'s largest value (−∞ when empty), in [`LANES`] lanes.
#[inline(always)]
fn max(v: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &a| m.max(a));
    for c in chunks {
        for i in 0..LANES {
            lanes[i] = if c[i] > lanes[i] { c[i] } else { lanes[i] };
        }
    }
    lanes.iter().fold(tail, |m, &a| m.max(a))
}

/// Each row `[d]` of `x` normalised (ε 1e-5, as `nn::layer_norm` has it), scaled by
/// `weight` and shifted by `bias`, into `y`.
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512dq+avx2+fma",
    "x86_64+avx2+fma"
))]
pub(super) fn layer_norm(x: &[f32], weight: &[f32], bias: &[f32], y: &mut [f32]) {
    let d = weight.len();
    for (row, out) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let mean = sum(row) / d as f32;
        for (o, v) in out.iter_mut().zip(row) {
            *o = (v - mean) * (v - mean);
        }
        let inv = 1.0 / (sum(out) / d as f32 + 1e-5).sqrt();
        for (((o, v), g), b) in out.iter_mut().zip(row).zip(weight).zip(bias) {
            *o = (v - mean) * inv * g + b;
        }
    }
}

/// One sample's attention for one head: `q`, `k` and `v` are `[t, dh]` views with row
/// stride `stride` into the sample's qkv; token `i` attends to the first `visible[i]`
/// tokens; each output row goes to `out` (row stride `out_stride`). Both products are
/// [`gemm`]'s, over the keys and the values packed as its weights; `s` is scratch.
#[allow(clippy::too_many_arguments)]
pub(super) fn attend(
    qkv: &[f32],
    (q, k, v): (usize, usize, usize),
    stride: usize,
    dh: usize,
    visible: &[usize],
    s: &mut AttentionScratch,
    out: &mut [f32],
    out_stride: usize,
) {
    let t = visible.len();
    let scale = 1.0 / (dh as f32).sqrt();
    let AttentionScratch {
        queries,
        panels,
        zeros,
        scores,
        heads,
    } = s;
    queries.clear();
    for i in 0..t {
        queries.extend(qkv[i * stride + q..][..dh].iter().map(|x| x * scale));
    }
    // The keys as weights [t outputs, dh inputs]: scores [t, t].
    pack(panels, dh, t, |o, i| qkv[o * stride + k + i]);
    zeros.clear();
    zeros.resize(t.max(dh), 0.0);
    scores.clear();
    scores.resize(t * t, 0.0);
    gemm(queries, dh, panels, &zeros[..t], t, scores);
    for (row, &seen) in scores.chunks_exact_mut(t).zip(visible) {
        softmax(&mut row[..seen]);
        row[seen..].iter_mut().for_each(|a| *a = 0.0);
    }
    // The values as weights [dh outputs, t inputs]: the head's output [t, dh].
    pack(panels, t, dh, |o, i| qkv[i * stride + v + o]);
    heads.clear();
    heads.resize(t * dh, 0.0);
    gemm(scores, t, panels, &zeros[..dh], dh, heads);
    for (i, row) in heads.chunks_exact(dh).enumerate() {
        out[i * out_stride..][..dh].copy_from_slice(row);
    }
}

/// Buffers [`attend`] reuses.
#[derive(Debug, Default)]
pub(super) struct AttentionScratch {
    queries: Vec<f32>,
    panels: Vec<f32>,
    zeros: Vec<f32>,
    scores: Vec<f32>,
    heads: Vec<f32>,
}

/// Weights `[outputs, inputs]`, read by `weight(o, i)`, into [`Packed`]'s panel layout.
fn pack(
    panels: &mut Vec<f32>,
    inputs: usize,
    outputs: usize,
    weight: impl Fn(usize, usize) -> f32,
) {
    panels.clear();
    panels.resize(outputs.div_ceil(PANEL) * inputs * PANEL, 0.0);
    for o in 0..outputs {
        let (p, j) = (o / PANEL, o % PANEL);
        for i in 0..inputs {
            panels[(p * inputs + i) * PANEL + j] = weight(o, i);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_a_few_ulp_of_std() {
        for i in -8700..8800 {
            let x = i as f32 * 0.01 + 0.003;
            let (got, want) = (exp(x), x.exp());
            assert!(
                ((got - want) / want).abs() < 4e-7,
                "exp({x}) = {got}, std gives {want}"
            );
        }
    }

    #[test]
    fn the_packed_product_is_the_plain_one_and_rows_do_not_mix() {
        let (k, n) = (37, 21);
        let w: Vec<f32> = (0..k * n)
            .map(|i| ((i * 7) % 13) as f32 * 0.1 - 0.6)
            .collect();
        let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.01).collect();
        let packed = Packed::new(&w, b.clone(), k, n);
        let m = 7;
        let x: Vec<f32> = (0..m * k)
            .map(|i| ((i * 5) % 11) as f32 * 0.2 - 1.0)
            .collect();
        let mut y = Vec::new();
        packed.forward(&x, m, &mut y);
        for r in 0..m {
            let mut alone = Vec::new();
            packed.forward(&x[r * k..][..k], 1, &mut alone);
            for o in 0..n {
                let want: f32 = (0..k).map(|i| x[r * k + i] * w[o * k + i]).sum::<f32>() + b[o];
                assert!((y[r * n + o] - want).abs() < 1e-4, "row {r}, output {o}");
                assert_eq!(y[r * n + o].to_bits(), alone[o].to_bits(), "row {r}");
            }
        }
    }
}
