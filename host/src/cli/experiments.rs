//! The options that measured no gain (docs/experiments.md): built only with the
//! `experiments` feature, so that those trials can be rerun, and never part of the shipped
//! recipe or of a default build's `--help`.

/// Their `--help` heading.
pub const EXPERIMENTAL: &str = "Experimental (measured no gain)";
