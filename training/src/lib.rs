//! Training in tch: MuST and the single-head baseline from a dataset ([`train`]: batches,
//! Adam with resumable moments, checkpoints, data-parallel shares), and a skill added to or
//! refined on a trained model with its backbone frozen ([`frozen`]: `expand`, `finetune`).

pub mod bench;
pub mod frozen;
pub mod train;

pub use cell::{self, perception};
pub use episodes::{
    dataset, device, episode, eval, exit, fsutil, plot, plugins, progss, shard, task,
};
