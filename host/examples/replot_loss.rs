//! Redraw a model folder's `loss.png` from its `loss.csv` (e.g. after the plot's look
//! changed), without retraining: `cargo run --release -p must --example replot_loss -- DIR`.

use std::path::PathBuf;

use must::train::{draw_loss_curve, read_loss_csv};

fn main() -> anyhow::Result<()> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or_else(|| anyhow::anyhow!("usage: replot_loss MODEL_DIR"))?,
    );
    draw_loss_curve(&dir, &read_loss_csv(&dir)?)?;
    println!("wrote {}", dir.join("loss.png").display());
    Ok(())
}
