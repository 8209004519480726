//! Profile the experimental plain-Rust backbone forward at batch 1:
//! `cargo run --release -p backbone --example native_forward -- 5000`.
use backbone::native::NativeBackbone;
use backbone::{Backbone, ModelConfig, Observation};

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(2000);
    let cfg = ModelConfig::small();
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let native = NativeBackbone::of(&Backbone::new(vs.root(), &cfg), &cfg);
    let obs = Observation::synthetic(&cfg, 1);
    let t = std::time::Instant::now();
    for _ in 0..n {
        let _ = std::hint::black_box(native.forward_tokens(&obs));
    }
    println!(
        "{:.3} ms a forward",
        t.elapsed().as_secs_f64() * 1e3 / n as f64
    );
}
