//! Episodes in the cell and what is made of them: tasks and their sequences ([`task`]),
//! ProGSS ([`progss`]), the experts' and the models' closed loops ([`episode`]), datasets
//! with their progress labels ([`dataset`]), evaluation and its reports ([`eval`], [`plot`]),
//! per-skill regression ([`regress`]), shards of a run ([`shard`]) and the policy server for a robot's controller ([`serve`]).
//!
//! A model runs through the plain-Rust engine (the `engine` crate) on the CPU, or with the
//! `libtorch` feature through tch ([`episode::LoadedModel`]).

pub mod dataset;
pub mod device;
pub mod episode;
pub mod eval;
pub mod exit;
pub mod parallel;
pub mod progss;
pub mod regress;
pub mod serve;
pub mod shard;
pub mod task;

/// Files and folders that appear whole or not at all (the workspace's one scheme).
pub use atomic_fs as fsutil;
pub use cell::{self, perception};
/// Line plots as PNG (loss curves, progress traces).
pub use figures::plot;
pub use plugins;
