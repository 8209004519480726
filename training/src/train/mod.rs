//! Training MuST and the single-head baseline from a dataset.

mod adam;
mod batches;
mod checkpoints;
mod ema;
mod parallel;
pub mod run;
mod samples;
mod trainer;

pub use self::adam::Adam;
pub use self::batches::batch_indices;
pub use self::checkpoints::{EMA_DIR, checkpoint_root, latest_checkpoint};
pub use self::parallel::{DataParallel, Share, replicas_on, share_losses, shares_of};
pub use self::samples::{
    Samples, load as load_samples, load_normalized as load_samples_normalized, load_trajectories,
};
pub use self::trainer::{
    GoalDraw, LossPoint, TrainOptions, chunk_weights, learning_rate, model_file, observation, train,
};

use std::path::Path;

use crate::plot::{LinePlot, PALETTE};

const LOSS_CSV_HEADER: &str = "step,action_l1,progress_l1";

/// Write `loss.csv` and `loss.png` (action and progress L1 against the step; log scale).
pub fn write_loss_curve(dir: &Path, losses: &[LossPoint]) -> anyhow::Result<()> {
    crate::fsutil::write_atomic(&dir.join("loss.csv"), loss_csv(losses).as_bytes())?;
    draw_loss_curve(dir, losses)
}

/// `losses` as the text of a `loss.csv`.
pub fn loss_csv(losses: &[LossPoint]) -> String {
    let mut csv = format!("{LOSS_CSV_HEADER}\n");
    for p in losses {
        csv.push_str(&format!("{},{:.6},{:.6}\n", p.step, p.action, p.progress));
    }
    csv
}

/// The losses of a model folder's `loss.csv`, as [`write_loss_curve`] wrote them.
pub fn read_loss_csv(dir: &Path) -> anyhow::Result<Vec<LossPoint>> {
    read_loss_file(&dir.join("loss.csv"))
}

/// The losses of a file in the form of `loss.csv`.
pub fn read_loss_file(path: &Path) -> anyhow::Result<Vec<LossPoint>> {
    let path = path.to_path_buf();
    let csv =
        std::fs::read_to_string(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let mut lines = csv.lines().enumerate();
    if lines.next().map(|(_, h)| h) != Some(LOSS_CSV_HEADER) {
        anyhow::bail!(
            "{}: the first line is not `{LOSS_CSV_HEADER}`",
            path.display()
        );
    }
    lines
        .map(|(n, line)| {
            let bad =
                || anyhow::anyhow!("{}:{}: expected {LOSS_CSV_HEADER}", path.display(), n + 1);
            let f: Vec<&str> = line.split(',').collect();
            let [step, action, progress] = f[..] else {
                return Err(bad());
            };
            Ok(LossPoint {
                step: step.parse().map_err(|_| bad())?,
                action: action.parse().map_err(|_| bad())?,
                progress: progress.parse().map_err(|_| bad())?,
            })
        })
        .collect()
}

/// Draw `loss.png` from the losses (nothing for an empty run).
pub fn draw_loss_curve(dir: &Path, losses: &[LossPoint]) -> anyhow::Result<()> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loss_csv_reads_back_what_was_written() {
        let dir = tempfile::tempdir().unwrap();
        let losses: Vec<LossPoint> = (0..5)
            .map(|i| LossPoint {
                step: i,
                action: 1.0 / (i + 1) as f64,
                progress: 0.25,
            })
            .collect();
        write_loss_curve(dir.path(), &losses).unwrap();
        let back = read_loss_csv(dir.path()).unwrap();
        assert_eq!(back.len(), losses.len());
        for (a, b) in losses.iter().zip(&back) {
            assert_eq!(a.step, b.step);
            assert!((a.action - b.action).abs() < 1e-6 && (a.progress - b.progress).abs() < 1e-6);
        }
        std::fs::write(
            dir.path().join("loss.csv"),
            "step,action_l1,progress_l1\n3,0.5\n",
        )
        .unwrap();
        let e = read_loss_csv(dir.path()).unwrap_err().to_string();
        assert!(e.contains("loss.csv:2"), "{e}");
    }
}
