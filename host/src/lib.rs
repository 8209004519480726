//! The `must` command line, and the crates it is made of under the names the commands and
//! the tests use: the rapier [`cell`], the plugin host ([`plugins`]), the plain-Rust model
//! ([`engine`]), the episodes, datasets, evaluation and server ([`episodes`]' modules), and
//! with the `train` feature the training crate's ([`train`], [`frozen`]).

pub mod cli;

pub use cell::{self, perception};
pub use engine;
pub use episodes::{
    dataset, device, episode, eval, exit, fsutil, parallel, plot, progss, regress, serve, shard,
    task,
};
pub use plugins;
#[cfg(feature = "train")]
pub use training::{frozen, train};
