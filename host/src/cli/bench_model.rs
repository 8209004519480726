//! `must bench-model`: the model's inference latency under both engines and its training
//! samples per second (`training::bench`); `scripts/bench-model.sh` runs it beside the
//! PyTorch reference and prints the ratios.

use std::path::PathBuf;
use std::process::ExitCode;

use training::bench::{Latency, Measured, Request};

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

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let request = Request {
        device: args.device.resolve()?,
        model: args.model,
        iters: args.iters,
        batches: args.batches,
        train_steps: args.train_steps,
        batch_size: args.batch_size,
        threads: args.threads,
        training_only: args.training_only,
    };
    let m = training::bench::run(&request)?;
    let (samples_per_sec, replicas) = (m.train_samples_per_sec, m.train_replicas);
    let training = format!(
        "training (batch {}, libtorch, {replicas} data-parallel shares): {samples_per_sec:.0} samples/s",
        request.batch_size
    );
    match (args.json, request.training_only) {
        (true, true) => println!(
            "{{\"impl\": \"rust\", \"train_samples_per_sec\": {samples_per_sec:.1}, \"train_replicas\": {replicas}}}"
        ),
        (true, false) => println!("{}", json(&m, &request)),
        (false, true) => println!("{training}"),
        (false, false) => {
            println!("on {}, {} threads", request.device.name(), request.threads);
            for (name, figures) in [("plain Rust", &m.native), ("libtorch", &m.libtorch)] {
                for (b, p50, p99) in figures {
                    println!(
                        "inference (batch {b}, backbone + {} heads + progress, {name}): p50 {p50:.3} ms, p99 {p99:.3} ms, {:.0} samples/s",
                        m.heads,
                        *b as f64 / p50 * 1e3
                    );
                }
            }
            println!("{training}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `m` as one JSON line, which `scripts/bench-model.sh` reads.
fn json(m: &Measured, r: &Request) -> String {
    let per_batch = |figures: &[Latency]| -> String {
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
    let (engine, inference) = m.headline();
    let (_, p50, p99) = inference[0];
    format!(
        "{{\"impl\": \"rust\", \"engine\": \"{engine}\", \"p50_ms\": {p50:.4}, \"p99_ms\": {p99:.4}, \"train_samples_per_sec\": {:.1}, \"train_replicas\": {}, \"inference\": {{{}}}, \"libtorch_inference\": {{{}}}, \"threads\": {}, \"device\": \"{}\"}}",
        m.train_samples_per_sec,
        m.train_replicas,
        per_batch(inference),
        per_batch(&m.libtorch),
        r.threads,
        r.device.name()
    )
}
