//! Small line plots written as PNG: loss curves and progress traces.
//!
//! Deliberately plain (axes, grid, coloured lines, no text): the numbers themselves go to a
//! CSV or JSON next to each plot.

use std::path::Path;

use image::{Rgb, RgbImage};

pub const BLUE: Rgb<u8> = Rgb([31, 119, 180]);
pub const ORANGE: Rgb<u8> = Rgb([255, 127, 14]);
pub const GREEN: Rgb<u8> = Rgb([44, 160, 44]);
pub const RED: Rgb<u8> = Rgb([214, 39, 40]);
pub const PURPLE: Rgb<u8> = Rgb([148, 103, 189]);
pub const PALETTE: [Rgb<u8>; 5] = [BLUE, ORANGE, GREEN, RED, PURPLE];

/// A canvas mapping data coordinates onto pixels.
pub struct Canvas {
    img: RgbImage,
    x: (f64, f64),
    y: (f64, f64),
    margin: u32,
}

impl Canvas {
    pub fn new(width: u32, height: u32, x: (f64, f64), y: (f64, f64)) -> Canvas {
        let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
        let margin = 20;
        let grey = Rgb([225, 225, 225]);
        for i in 0..=4 {
            let py = margin + (height - 2 * margin) * i / 4;
            for px in margin..width - margin {
                img.put_pixel(px, py, grey);
            }
        }
        for py in margin..=height - margin {
            img.put_pixel(margin, py, Rgb([0, 0, 0]));
        }
        for px in margin..width - margin {
            img.put_pixel(px, height - margin, Rgb([0, 0, 0]));
        }
        Canvas { img, x, y, margin }
    }

    fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let (w, h) = (self.img.width() as f64, self.img.height() as f64);
        let m = self.margin as f64;
        let fx = (x - self.x.0) / (self.x.1 - self.x.0).max(1e-12);
        let fy = (y - self.y.0) / (self.y.1 - self.y.0).max(1e-12);
        (m + fx * (w - 2.0 * m), h - m - fy * (h - 2.0 * m))
    }

    /// A polyline through `points`.
    pub fn line(&mut self, points: &[(f64, f64)], color: Rgb<u8>) {
        for w in points.windows(2) {
            let (a, b) = (self.to_px(w[0].0, w[0].1), self.to_px(w[1].0, w[1].1));
            let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
            for i in 0..=n {
                let t = i as f64 / n as f64;
                let (px, py) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                for d in [(0, 0), (0, 1), (1, 0)] {
                    let (x, y) = (px as i64 + d.0, py as i64 + d.1);
                    if x >= 0
                        && y >= 0
                        && (x as u32) < self.img.width()
                        && (y as u32) < self.img.height()
                    {
                        self.img.put_pixel(x as u32, y as u32, color);
                    }
                }
            }
        }
    }

    /// A filled band from `x0` to `x1` at the bottom of the plot (e.g. which skill ran).
    pub fn band(&mut self, x0: f64, x1: f64, row: u32, color: Rgb<u8>) {
        let (a, _) = self.to_px(x0, self.y.0);
        let (b, _) = self.to_px(x1, self.y.0);
        let y0 = self.img.height() - self.margin + 3 + row * 5;
        for px in a.max(0.0) as u32..(b as u32).min(self.img.width()) {
            for py in y0..(y0 + 4).min(self.img.height()) {
                self.img.put_pixel(px, py, color);
            }
        }
    }

    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let mut bytes = Vec::new();
        self.img
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .map_err(|e| anyhow::anyhow!("encoding {}: {e}", path.display()))?;
        crate::fsutil::write_atomic(path, &bytes)
    }
}
