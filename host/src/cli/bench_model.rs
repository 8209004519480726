//! `must bench-model`: inference latency (backbone + every head + progress) at each of a
//! few batch sizes, and training samples per second, on synthetic inputs of the model's
//! shapes. The same measurement of the PyTorch reference, eager and compiled, is
//! `backbone/reference/bench.py`; `scripts/bench-model.sh` runs both and prints the ratios.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use backbone::{Model, ModelConfig, Observation, PolicyKind};
use tch::{Kind, Tensor, nn, nn::OptimizerConfig};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Model folder (default: a freshly initialised MuST model with four skills).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Timed inferences at the first batch size (a quarter as many, at least 20, at the
    /// others).
    #[arg(long, default_value_t = 300)]
    pub iters: usize,
    /// Inference batch sizes; the first one's figures are `p50_ms` and `p99_ms`.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    pub batches: Vec<i64>,
    /// Timed training steps (batch `--batch-size`).
    #[arg(long, default_value_t = 40)]
    pub train_steps: usize,
    #[arg(long, default_value_t = 64)]
    pub batch_size: i64,
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    pub threads: i32,
    /// Print one JSON line instead of text.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: super::DeviceArgs,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// p50 and p99 of one forward pass `forward`, in ms, after a warm-up.
fn time_inference(iters: usize, forward: impl Fn() -> backbone::Outputs) -> (f64, f64) {
    for _ in 0..20 {
        forward();
    }
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t = Instant::now();
        let out = forward();
        // Read a value so the work is done before the clock stops.
        let _ = out.chunks[0].double_value(&[0, 0, 0]);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    (percentile(&times, 0.5), percentile(&times, 0.99))
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    tch::set_num_threads(args.threads);
    tch::manual_seed(0);
    let device = args.device.resolve()?;
    let model = match &args.model {
        Some(dir) => backbone::load(dir, device)?.0,
        None => {
            let skills = ["flip", "pick", "pack", "push"]
                .iter()
                .map(|s| s.to_string())
                .collect();
            Model::new(ModelConfig::small(), PolicyKind::Must, skills, device)
        }
    };
    let cfg = model.config.clone();
    if args.batches.is_empty() || args.batches.iter().any(|&b| b < 1) {
        anyhow::bail!("--batches: every batch size must be at least 1");
    }
    // The same inference by the experimental plain-Rust forward (one thread, no libtorch
    // call; the inputs and outputs are still tensors), CPU only.
    let native = (device == tch::Device::Cpu).then(|| backbone::native::NativeModel::of(&model));
    let mut inference = Vec::new();
    let mut native_inference = Vec::new();
    for (i, &b) in args.batches.iter().enumerate() {
        let iters = if i == 0 {
            args.iters
        } else {
            (args.iters / 4).max(20)
        };
        let obs = Observation::synthetic(&cfg, b).to_device(device);
        let (p50, p99) = time_inference(iters, || tch::no_grad(|| model.forward_all(&obs)));
        inference.push((b, p50, p99));
        if let Some(native) = &native {
            let (p50, p99) = time_inference(iters, || native.forward_all(&obs));
            native_inference.push((b, p50, p99));
        }
    }
    let (_, p50, p99) = inference[0];

    // Training: what one MuST step does — backbone, one head, progress head; L1 losses;
    // backward; Adam on each part.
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
    let mut opts = vec![nn::Adam::default().build(&model.backbone.vs, 1e-4)?];
    if let Some(p) = &model.progress {
        opts.push(nn::Adam::default().build(&p.vs, 1e-4)?);
    }
    opts.push(nn::Adam::default().build(&model.heads[0].1.vs, 1e-4)?);
    let mut step = || {
        let r = model.backbone.module.forward(&batch);
        let mut loss = (model.heads[0].1.module.forward(&r) - &target)
            .abs()
            .mean(Kind::Float);
        if let Some(p) = &model.progress {
            loss += (p.module.forward(&r) - &labels).abs().mean(Kind::Float);
        }
        opts.iter_mut().for_each(|o| o.zero_grad());
        loss.backward();
        opts.iter_mut().for_each(|o| o.step());
        loss.double_value(&[])
    };
    for _ in 0..3 {
        step();
    }
    let t = Instant::now();
    for _ in 0..args.train_steps {
        step();
    }
    let samples_per_sec =
        (args.train_steps as i64 * args.batch_size) as f64 / t.elapsed().as_secs_f64();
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
    if args.json {
        println!(
            "{{\"impl\": \"rust-tch\", \"p50_ms\": {p50:.4}, \"p99_ms\": {p99:.4}, \"train_samples_per_sec\": {samples_per_sec:.1}, \"inference\": {{{}}}, \"native_inference\": {{{}}}, \"threads\": {}, \"device\": \"{}\"}}",
            per_batch(&inference),
            per_batch(&native_inference),
            args.threads,
            super::device_name(device)
        );
    } else {
        println!("on {}", super::device_name(device));
        for (b, p50, p99) in &inference {
            println!(
                "inference (batch {b}, backbone + {} heads + progress): p50 {p50:.3} ms, p99 {p99:.3} ms, {:.0} samples/s",
                model.heads.len(),
                *b as f64 / p50 * 1e3
            );
        }
        for (b, p50, p99) in &native_inference {
            println!(
                "the same in plain Rust (experimental, one thread; batch {b}): p50 {p50:.3} ms, p99 {p99:.3} ms, {:.0} samples/s",
                *b as f64 / p50 * 1e3
            );
        }
        println!(
            "training (batch {}): {samples_per_sec:.0} samples/s",
            args.batch_size
        );
    }
    Ok(ExitCode::SUCCESS)
}
