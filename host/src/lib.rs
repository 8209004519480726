//! The `must` host: plugin registry, the rapier cell, datasets, evaluation and reports.

/// The rapier cell (the `cell` crate).
pub use cell;
pub mod cli;
pub mod dataset;
pub mod device;
pub mod episode;
pub mod eval;
pub mod exit;
#[cfg(feature = "train")]
pub mod frozen;
/// Files and folders that appear whole or not at all (the workspace's one scheme).
pub use atomic_fs as fsutil;
pub mod parallel;
pub use cell::perception;
pub mod plot;
/// The plugin host (the `plugins` crate).
pub use plugins;
pub mod progss;
pub mod serve;
pub mod shard;
pub mod task;
#[cfg(feature = "train")]
pub mod train;
