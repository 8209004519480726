//! The options that measured no gain (docs/experiments.md): built only with the
//! `experiments` feature, so that those trials can be rerun, and never part of the shipped
//! recipe or of a default build's `--help`.

use crate::train::run::Experimental;

/// Their `--help` heading.
const EXPERIMENTAL: &str = "Experimental (measured no gain)";

/// `must train`'s.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// `SKILL=W`: give a MuST skill W batches per round of the schedule instead of one
    /// (repeatable).
    #[arg(long = "skill-weight", value_name = "SKILL=W", help_heading = EXPERIMENTAL)]
    pub skill_weights: Vec<String>,
    /// Ship an exponential moving average of the weights with this decay per step
    /// (0: the last weights). The last raw weights stay in `<DIR>.ckpt/` beside it.
    #[arg(long, value_parser = super::numbers::decay, value_name = "DECAY", default_value_t = 0.0, help_heading = EXPERIMENTAL)]
    pub ema: f64,
    /// MuST: every batch holds every skill (shared by --skill-weight) and every head is
    /// updated every step, instead of batches that alternate between skills.
    #[arg(long, help_heading = EXPERIMENTAL)]
    pub mixed_batches: bool,
    /// A fresh model's token width (a multiple of the 4 attention heads) instead of 64.
    #[arg(long, value_parser = super::numbers::token_width, value_name = "N", help_heading = EXPERIMENTAL)]
    pub dim: Option<i64>,
    /// A fresh model's transformer layers instead of 2.
    #[arg(long, value_parser = super::numbers::layers, value_name = "N", help_heading = EXPERIMENTAL)]
    pub layers: Option<i64>,
}

impl TrainArgs {
    pub fn request(self) -> Experimental {
        Experimental {
            skill_weights: self.skill_weights,
            ema: self.ema,
            mixed_batches: self.mixed_batches,
            dim: self.dim,
            layers: self.layers,
        }
    }
}

/// `must eval`'s.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Temporal ensembling: run the weighted mean of every overlapping chunk's action, an
    /// older prediction weighted by exp(-DECAY · its age in steps). Default: the model's own
    /// setting (off for the shipped models).
    #[arg(
        value_parser = super::numbers::rate_f32,
        long,
        value_name = "DECAY",
        help_heading = EXPERIMENTAL
    )]
    pub ensemble: Option<f32>,
}
