//! `--batch` and `--inference`: how many consecutive model episodes form a block that
//! steps in lockstep, sharing each forward pass, and what computes that pass.

pub use crate::episode::Engine;

#[derive(Debug, Clone, clap::Args)]
pub struct BatchArgs {
    /// Under libtorch, model episodes in a block: the run's episodes go in blocks of N
    /// consecutive ones, each block's episodes stepping side by side and sharing every
    /// forward pass. 1 runs each episode alone, exactly as before batching; a larger batch
    /// may round differently in the forward pass (results are fixed by the seed and the
    /// batch, whatever the shard or a resumed run holds). Under the plain-Rust engine no
    /// result depends on it: the episodes in flight are max(2N, 48).
    #[arg(long = "batch", value_name = "N", default_value_t = 8, value_parser = super::numbers::batch::<usize>)]
    pub size: usize,
    /// What computes the model's inferences: `native` (plain Rust on the CPU, whose every
    /// episode's numbers are the same at any batch), `libtorch` (tch; the path of the
    /// reports from before, on the CPU or a GPU), `auto` (native on the CPU, libtorch on a
    /// GPU).
    #[arg(long, value_enum, value_name = "ENGINE", default_value_t = Engine::Auto)]
    pub inference: Engine,
}
