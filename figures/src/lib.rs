//! Figures as image files, for reports a reader opens in a browser: line plots written as
//! PNG ([`plot`]: loss curves, progress traces) and animations written as GIF
//! ([`animation`]: what a model saw at each inference, with the skill it ran and each ρ).
//!
//! Both draw with plotters into an in-memory bitmap and an embedded font, so nothing
//! depends on the fonts a machine happens to have, and both write atomically. The crate
//! knows nothing of the cell or the model: callers hand it numbers and pixels. That keeps it
//! off the build's long path (it compiles beside the physics), and keeps its pixel loops
//! optimised in the light build, where the episodes crate that calls it is not.

pub mod animation;
pub mod plot;

pub use plotters::style::RGBColor;
