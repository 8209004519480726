//! Training MuST and the single-head baseline from a dataset.

mod ema;
mod samples;
mod trainer;

pub use self::samples::{Samples, load as load_samples};
pub use self::trainer::{
    EMA_DIR, LossPoint, TrainOptions, checkpoint_root, latest_checkpoint, model_file, train,
};

use std::path::Path;

use crate::plot::{LinePlot, PALETTE};

/// Write `loss.csv` and `loss.png` (action and progress L1 against the step; log scale).
pub fn write_loss_curve(dir: &Path, losses: &[LossPoint]) -> anyhow::Result<()> {
    let mut csv = String::from("step,action_l1,progress_l1\n");
    for p in losses {
        csv.push_str(&format!("{},{:.6},{:.6}\n", p.step, p.action, p.progress));
    }
    crate::fsutil::write_atomic(&dir.join("loss.csv"), csv.as_bytes())?;
    if losses.is_empty() {
        return Ok(());
    }
    // Smooth over a window so the curve reads at a glance.
    let smooth = |f: &dyn Fn(&LossPoint) -> f64| -> Vec<(f64, f64)> {
        let w = (losses.len() / 100).max(1);
        losses
            .chunks(w)
            .map(|c| {
                (
                    c[0].step as f64,
                    (c.iter().map(f).sum::<f64>() / c.len() as f64)
                        .max(1e-6)
                        .log10(),
                )
            })
            .collect()
    };
    let action = smooth(&|p| p.action);
    let progress = smooth(&|p| p.progress);
    // A single-head run has no progress loss (recorded as 0, floored at 1e-6).
    let has_progress = progress.iter().any(|p| p.1 > -5.9);
    let ys = action
        .iter()
        .chain(progress.iter().filter(|_| has_progress))
        .map(|p| p.1);
    let (lo, hi) = ys.fold((f64::MAX, f64::MIN), |(a, b), y| (a.min(y), b.max(y)));
    let x1 = losses.last().map_or(1.0, |p| p.step as f64).max(1.0);
    let mut plot = LinePlot::new(
        "training loss",
        "step",
        "L1 (log scale)",
        losses[0].step as f64..x1,
        lo - 0.1..hi + 0.1,
    );
    plot.log10_y = true;
    plot.series("action L1 (normalised, chunk-weighted)", action, PALETTE[0]);
    if has_progress {
        plot.series("progress L1", progress, PALETTE[1]);
    }
    plot.save(&dir.join("loss.png"), 800, 400)
}
