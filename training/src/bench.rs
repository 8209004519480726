//! The model's benchmark (`must bench-model`): inference latency (backbone + every head +
//! progress) at each of a few batch sizes, and training samples per second, on synthetic
//! inputs of the model's shapes. Inference is timed under both engines: the plain-Rust one
//! that `eval` and `regress` use on a CPU (from the host's byte images, the rows shared
//! over the threads) and libtorch (from tensors); training is libtorch's. The same
//! measurement of the PyTorch reference, eager and compiled, is
//! `backbone/reference/bench.py`; `scripts/bench-model.sh` runs both and prints the ratios.

use std::path::PathBuf;
use std::time::Instant;

use backbone::native::{HostRows, NativeModel, Row};
use backbone::{Model, ModelConfig, Observation, PolicyKind};
use tch::{Kind, Tensor};

use crate::device::Device;
use crate::train::{self, DataParallel};

/// What to time, and where.
pub struct Request {
    /// Model folder (`None`: a freshly initialised MuST model with four skills).
    pub model: Option<PathBuf>,
    /// Timed inferences at the first batch size (a quarter as many, at least 20, at the
    /// others).
    pub iters: usize,
    /// Inference batch sizes.
    pub batches: Vec<i64>,
    /// Timed training steps of `batch_size` samples.
    pub train_steps: usize,
    pub batch_size: i64,
    /// libtorch's threads, and the plain-Rust engine's.
    pub threads: i32,
    /// Time training alone.
    pub training_only: bool,
    pub device: Device,
}

/// One batch size's inference latency: the batch, p50 and p99 in ms.
pub type Latency = (i64, f64, f64);

/// What was measured.
pub struct Measured {
    /// Under the plain-Rust engine (on a CPU; empty elsewhere, or with `training_only`).
    pub native: Vec<Latency>,
    /// Under libtorch (empty with `training_only`).
    pub libtorch: Vec<Latency>,
    pub train_samples_per_sec: f64,
    /// The data-parallel shares a training step was cut into.
    pub train_replicas: usize,
    /// The model's action heads.
    pub heads: usize,
}

impl Measured {
    /// The figures of the engine eval runs here: the plain-Rust one on a CPU.
    pub fn headline(&self) -> (&'static str, &[Latency]) {
        if self.native.is_empty() {
            ("libtorch", &self.libtorch)
        } else {
            ("native", &self.native)
        }
    }
}

/// Time `r`.
pub fn run(r: &Request) -> anyhow::Result<Measured> {
    tch::set_num_threads(r.threads);
    tch::manual_seed(0);
    let device = r.device.tch();
    let mut model = match &r.model {
        Some(dir) => backbone::load(dir, device)?.0,
        None => {
            let skills = ["flip", "pick", "pack", "push"]
                .iter()
                .map(|s| s.to_string())
                .collect();
            Model::new(ModelConfig::small(), PolicyKind::Must, skills, device)
        }
    };
    let (native, libtorch) = if r.training_only {
        (Vec::new(), Vec::new())
    } else {
        inference(&model, r)?
    };
    let (train_samples_per_sec, train_replicas) = training(&mut model, r, device)?;
    Ok(Measured {
        native,
        libtorch,
        train_samples_per_sec,
        train_replicas,
        heads: model.heads.len(),
    })
}

/// Inference latency at each batch size of `r`: under the plain-Rust engine (on a CPU,
/// from the host's byte images), and under libtorch.
fn inference(model: &Model, r: &Request) -> anyhow::Result<(Vec<Latency>, Vec<Latency>)> {
    if r.batches.is_empty() {
        anyhow::bail!("--batches: give at least one batch size");
    }
    let device = r.device.tch();
    let native = (device == tch::Device::Cpu).then(|| backbone::native::native_of(model));
    let mut libtorch = Vec::new();
    let mut native_inference = Vec::new();
    for (i, &b) in r.batches.iter().enumerate() {
        let iters = if i == 0 {
            r.iters
        } else {
            (r.iters / 4).max(20)
        };
        let obs = Observation::synthetic(&model.config, b);
        if let Some(native) = &native {
            let inputs = HostRows::of(&obs);
            let rows = inputs.rows();
            let threads = r.threads.max(1) as usize;
            let (p50, p99) = time_inference(iters, || native_outputs(native, &rows, threads));
            native_inference.push((b, p50, p99));
        }
        let obs = obs.to_device(device);
        let (p50, p99) = time_inference(iters, || {
            let out = tch::no_grad(|| model.forward_all(&obs));
            out.chunks[0].double_value(&[0, 0, 0]) as f32
        });
        libtorch.push((b, p50, p99));
    }
    Ok((native_inference, libtorch))
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// p50 and p99 of one forward pass `forward`, in ms, after a warm-up; `forward` returns a
/// value of its output, read so that the work is done before the clock stops.
fn time_inference(iters: usize, forward: impl Fn() -> f32) -> (f64, f64) {
    for _ in 0..20 {
        std::hint::black_box(forward());
    }
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t = Instant::now();
        std::hint::black_box(forward());
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    (percentile(&times, 0.5), percentile(&times, 0.99))
}

/// What the plain-Rust engine computes for eval's rows: each row's tokens, its progress and
/// every head's chunk, the rows cut into `threads` even parts run side by side (a row's
/// numbers do not depend on the rows beside it). Returns one output value.
fn native_outputs(native: &NativeModel, rows: &[Row], threads: usize) -> f32 {
    let part = |rows: &[Row]| -> f32 {
        let tokens = native.tokens_of(rows);
        let progress = native.progress_of(&tokens, usize::MAX).unwrap_or_default();
        let mut last = progress.last().copied().unwrap_or(0.0);
        for sample in tokens.chunks_exact(native.sample_len()) {
            for h in 0..native.heads() {
                last += native.chunk_of(h, sample)[0];
            }
        }
        last
    };
    let size = rows.len().div_ceil(threads.max(1));
    let mut parts = rows.chunks(size.max(1));
    let Some(first) = parts.next() else {
        return 0.0;
    };
    std::thread::scope(|s| {
        let others: Vec<_> = parts.map(|p| s.spawn(move || part(p))).collect();
        others
            .into_iter()
            .map(|h| h.join().expect("a native forward pass panicked"))
            .fold(part(first), |a, b| a + b)
    })
}

/// Training samples per second (and the data-parallel shares a step was cut into): what one
/// `must train` step does — backbone, one head, progress head; chunk-weighted L1 losses;
/// backward; Adam on each part — with the batch cut into as many shares as `must train
/// --threads` cuts it (train::parallel).
fn training(
    model: &mut Model,
    args: &Request,
    device: tch::Device,
) -> anyhow::Result<(f64, usize)> {
    let cfg = model.config.clone();
    let batch = Observation::synthetic(&cfg, args.batch_size).to_device(device);
    let target = Tensor::randn(
        [args.batch_size, cfg.chunk_len, cfg.action_dim],
        (Kind::Float, device),
    );
    // The core progress head's outputs (a skill added by `must expand` has its own).
    let n = model.progress.as_ref().map_or(0, |p| {
        tch::no_grad(|| p.module.forward(&model.backbone.module.forward(&batch))).size()[1]
    });
    let labels = Tensor::rand([args.batch_size, n.max(1)], (Kind::Float, device));
    let mut opts = vec![train::Adam::new(&model.backbone.vs)];
    if let Some(p) = &model.progress {
        opts.push(train::Adam::new(&p.vs));
    }
    opts.push(train::Adam::new(&model.heads[0].1.vs));
    // As `must train` runs a backbone it trains.
    model.backbone.module.set_channels_last(true);
    let weights = train::chunk_weights(cfg.chunk_len, None).to_device(device);
    let mut parallel = DataParallel::new(model, args.threads.max(1) as usize, &weights);
    let replicas = parallel.replicas();
    let rows: Vec<i64> = (0..args.batch_size).collect();
    let progress = model.progress.is_some();
    let shares = || {
        train::shares_of(&[(0, rows.clone())], replicas, |idx| {
            let take = |t: &Tensor| t.index_select(0, idx);
            (
                batch.index_select(idx),
                take(&target),
                progress.then(|| take(&labels)),
            )
        })
    };
    let mut step = || -> anyhow::Result<f64> {
        opts.iter_mut().for_each(|o| o.zero_grad());
        let (action, progress) = parallel.backward(model, shares())?;
        opts.iter_mut().for_each(|o| o.step(1e-4));
        parallel.sync();
        Ok(action + progress)
    };
    for _ in 0..3 {
        step()?;
    }
    let t = Instant::now();
    for _ in 0..args.train_steps {
        step()?;
    }
    let samples_per_sec =
        (args.train_steps as i64 * args.batch_size) as f64 / t.elapsed().as_secs_f64();
    Ok((samples_per_sec, replicas))
}
