//! The recipe of `must expand` and `must finetune`: the defaults that reached the expansion
//! targets (docs/experiments.md, "Adding a skill on a frozen backbone").

/// Demonstrations and optimiser steps of an added skill, and of a refined one.
pub const EXPAND_EPISODES: u64 = 400;
pub const EXPAND_STEPS: u64 = 6000;
pub const FINETUNE_EPISODES: u64 = 100;
pub const FINETUNE_STEPS: u64 = 1000;
/// ProGSS hysteresis of an added skill: its progress output, learnt on the frozen backbone,
/// dips to 0.6–0.8 in the next skill's states, and with the paper's rule ProGSS took the
/// finished skill up again in 11 of 40 center-n-pack episodes.
pub const EXPAND_HYSTERESIS: f32 = 0.4;

/// Peak learning rates: a new head from scratch, and a trained one refined (at 3e-3 a
/// fine-tuned center lost 2 of 40 regression episodes; at 3e-4 it kept within noise).
pub const EXPAND_LR: f64 = 3e-3;
pub const FINETUNE_LR: f64 = 3e-4;
