//! The MuST model without libtorch: everything that runs a trained model on a CPU.
//!
//! - [`config`]: the architecture's numbers (`[config]` in `model.toml`) and the
//!   instruction vocabulary;
//! - [`file`]: `model.toml`, which records how each part was made and the fingerprint of
//!   the backbone each head was trained on;
//! - [`weights`]: a part's safetensors tensors, taken by name and shape;
//! - [`native`]: the forward pass in plain Rust ([`NativeModel`]), which `eval`, `regress`
//!   and `serve` run on a CPU.
//!
//! The model in tch (training, and inference on a GPU) is the `backbone` crate, which
//! builds on this one; a build of `must` without its `train` feature needs nothing else.

pub mod config;
pub mod file;
pub mod machine;
pub mod native;
pub mod weights;

pub use crate::config::{ModelConfig, VOCAB, tokenize};
pub use crate::file::{
    CheckpointError, ClosedLoopDefaults, HeadEntry, HeadInput, Made, ModelFile, Normalization,
    OpenLoop, Origin, PolicyKind, ProgressEntry, ProgressPart, SINGLE_HEAD, TrainingInfo,
    read_model_file,
};
pub use crate::native::NativeModel;
