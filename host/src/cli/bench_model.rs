//! `must bench-model`: inference latency (backbone + every head + progress) at each of a
//! few batch sizes, and training samples per second, on synthetic inputs of the model's
//! shapes. Inference is timed under both engines: the plain-Rust one that `eval` and
//! `regress` use on a CPU (`--inference native`, from the host's byte images, the rows
//! shared over `--threads` threads) and libtorch (`--inference libtorch`, from tensors);
//! training is libtorch's. The same measurement of the PyTorch reference, eager and
//! compiled, is `backbone/reference/bench.py`; `scripts/bench-model.sh` runs both and
//! prints the ratios.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use backbone::native::{HostRows, NativeModel, Row};
use backbone::{Model, ModelConfig, Observation, PolicyKind};
use tch::{Kind, Tensor};

use crate::train::{self, DataParallel};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Model folder (default: a freshly initialised MuST model with four skills).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Timed inferences at the first batch size (a quarter as many, at least 20, at the
    /// others).
    #[arg(long, value_parser = super::numbers::iterations::<usize>, default_value_t = 300)]
    pub iters: usize,
    /// Inference batch sizes; the first one's figures are `p50_ms` and `p99_ms`.
    #[arg(long, value_parser = super::numbers::batch::<i64>, value_delimiter = ',', default_value = "1,16,64")]
    pub batches: Vec<i64>,
    /// Timed training steps (batch `--batch-size`).
    #[arg(long, value_parser = super::numbers::iterations::<usize>, default_value_t = 40)]
    pub train_steps: usize,
    #[arg(long, value_parser = super::numbers::batch::<i64>, default_value_t = 64)]
    pub batch_size: i64,
    /// Threads: libtorch's pool, and the plain-Rust engine's (a pass's rows shared
    /// evenly, as eval shares its episodes over the cores).
    #[arg(long, value_parser = super::numbers::threads, default_value_t = 2)]
    pub threads: i32,
    /// Print one JSON line instead of text.
    #[arg(long)]
    pub json: bool,
    /// Time training alone (`scripts/bench-model.sh` alternates such rounds with
    /// PyTorch's).
    #[arg(long)]
    pub training_only: bool,
    #[command(flatten)]
    pub device: super::DeviceArgs,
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

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    tch::set_num_threads(args.threads);
    tch::manual_seed(0);
    let on = args.device.resolve()?;
    let device = on.tch();
    let mut model = match &args.model {
        Some(dir) => backbone::load(dir, device)?.0,
        None => {
            let skills = ["flip", "pick", "pack", "push"]
                .iter()
                .map(|s| s.to_string())
                .collect();
            Model::new(ModelConfig::small(), PolicyKind::Must, skills, device)
        }
    };
    if args.training_only {
        let (samples_per_sec, replicas) = training(&mut model, &args, device)?;
        if args.json {
            println!(
                "{{\"impl\": \"rust\", \"train_samples_per_sec\": {samples_per_sec:.1}, \"train_replicas\": {replicas}}}"
            );
        } else {
            println!(
                "training (batch {}, libtorch, {replicas} data-parallel shares): {samples_per_sec:.0} samples/s",
                args.batch_size
            );
        }
        return Ok(ExitCode::SUCCESS);
    }
    let cfg = model.config.clone();
    if args.batches.is_empty() {
        anyhow::bail!("--batches: give at least one batch size");
    }
    // The plain-Rust engine where it is eval's (a CPU), from the host's byte images.
    let native = (device == tch::Device::Cpu).then(|| backbone::native::native_of(&model));
    let mut libtorch = Vec::new();
    let mut native_inference = Vec::new();
    for (i, &b) in args.batches.iter().enumerate() {
        let iters = if i == 0 {
            args.iters
        } else {
            (args.iters / 4).max(20)
        };
        let obs = Observation::synthetic(&cfg, b);
        if let Some(native) = &native {
            let inputs = HostRows::of(&obs);
            let rows = inputs.rows();
            let threads = args.threads.max(1) as usize;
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
    // The headline figures are the engine eval runs here.
    let inference = if native_inference.is_empty() {
        &libtorch
    } else {
        &native_inference
    };
    let (_, p50, p99) = inference[0];

    let (samples_per_sec, replicas) = training(&mut model, &args, device)?;
    let per_batch = |figures: &[(i64, f64, f64)]| -> String {
        let v: Vec<String> = figures
            .iter()
            .map(|(b, p50, p99)| {
                format!(
                    "\"{b}\": {{\"p50_ms\": {p50:.4}, \"p99_ms\": {p99:.4}, \"samples_per_sec\": {:.1}}}",
                    *b as f64 / p50 * 1e3
                )
            })
            .collect();
        v.join(", ")
    };
    let engine = if native_inference.is_empty() {
        "libtorch"
    } else {
        "native"
    };
    if args.json {
        println!(
            "{{\"impl\": \"rust\", \"engine\": \"{engine}\", \"p50_ms\": {p50:.4}, \"p99_ms\": {p99:.4}, \"train_samples_per_sec\": {samples_per_sec:.1}, \"train_replicas\": {replicas}, \"inference\": {{{}}}, \"libtorch_inference\": {{{}}}, \"threads\": {}, \"device\": \"{}\"}}",
            per_batch(inference),
            per_batch(&libtorch),
            args.threads,
            on.name()
        );
    } else {
        println!("on {}, {} threads", on.name(), args.threads);
        let heads = model.heads.len();
        for (name, figures) in [("plain Rust", &native_inference), ("libtorch", &libtorch)] {
            for (b, p50, p99) in figures {
                println!(
                    "inference (batch {b}, backbone + {heads} heads + progress, {name}): p50 {p50:.3} ms, p99 {p99:.3} ms, {:.0} samples/s",
                    *b as f64 / p50 * 1e3
                );
            }
        }
        println!(
            "training (batch {}, libtorch, {replicas} data-parallel shares): {samples_per_sec:.0} samples/s",
            args.batch_size
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Training samples per second (and the data-parallel shares a step was cut into): what one
/// `must train` step does — backbone, one head, progress head; chunk-weighted L1 losses;
/// backward; Adam on each part — with the batch cut into as many shares as `must train
/// --threads` cuts it (train::parallel).
fn training(model: &mut Model, args: &Args, device: tch::Device) -> anyhow::Result<(f64, usize)> {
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
