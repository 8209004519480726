//! Redraw a model folder's `loss.png` from its `loss.csv` (e.g. after the plot's look
//! changed), without retraining: `cargo run --release -p must --example replot_loss -- DIR`.

use std::path::PathBuf;

use must::train::{LossPoint, write_loss_curve};

fn main() -> anyhow::Result<()> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or_else(|| anyhow::anyhow!("usage: replot_loss MODEL_DIR"))?,
    );
    let csv_path = dir.join("loss.csv");
    let csv = std::fs::read_to_string(&csv_path)
        .map_err(|e| anyhow::anyhow!("{}: {e}", csv_path.display()))?;
    let mut losses = Vec::new();
    for (n, line) in csv.lines().enumerate().skip(1) {
        let bad = || {
            anyhow::anyhow!(
                "{}:{}: expected step,action,progress",
                csv_path.display(),
                n + 1
            )
        };
        let mut f = line.split(',');
        let mut next = || f.next().ok_or_else(bad);
        let step = next()?.parse().map_err(|_| bad())?;
        let action = next()?.parse().map_err(|_| bad())?;
        let progress = next()?.parse().map_err(|_| bad())?;
        losses.push(LossPoint {
            step,
            action,
            progress,
        });
    }
    write_loss_curve(&dir, &losses)?;
    println!("wrote {}", dir.join("loss.png").display());
    Ok(())
}
