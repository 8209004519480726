//! Line plots written as PNG: loss curves and progress traces, with titles, labelled axes
//! and a legend, so a plot reads on its own.
//!
//! Drawn by plotters into an in-memory bitmap with an embedded font (DejaVu Sans Mono,
//! `figures/assets`), so nothing depends on the fonts a machine happens to have; encoded by
//! `png` and written atomically. The numbers themselves go to a CSV or JSON beside each
//! plot.

use std::ops::Range;
use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::FontStyle;

pub const PALETTE: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];

const FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");
pub(crate) const FAMILY: &str = "sans-serif";

pub(crate) fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a font shipped in the source tree; a failure here is a build defect.
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .unwrap_or_else(|_| panic!("the embedded plot font is not a valid font"));
    });
}

/// One named line.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
}

/// A plot of lines over a shared x axis, optionally with a strip of coloured spans under
/// them (e.g. which skill ran when).
pub struct LinePlot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x: Range<f64>,
    pub y: Range<f64>,
    /// The y values are log10 of the quantity: ticks read as the quantity itself.
    pub log10_y: bool,
    pub series: Vec<Series>,
    /// Spans `[x0, x1)` drawn in a strip below the lines, with the strip's name.
    pub spans: Vec<(f64, f64, RGBColor)>,
    pub spans_label: String,
    /// Moments marked by a dashed vertical line with a label at its top (x, label).
    pub marks: Vec<(f64, String)>,
}

impl LinePlot {
    pub fn new(title: &str, x_label: &str, y_label: &str, x: Range<f64>, y: Range<f64>) -> Self {
        LinePlot {
            title: title.to_string(),
            x_label: x_label.to_string(),
            y_label: y_label.to_string(),
            x,
            y,
            log10_y: false,
            series: Vec::new(),
            spans: Vec::new(),
            spans_label: String::new(),
            marks: Vec::new(),
        }
    }

    pub fn series(&mut self, name: &str, points: Vec<(f64, f64)>, color: RGBColor) {
        self.series.push(Series {
            name: name.to_string(),
            points,
            color,
        });
    }

    /// Render at `width × height` pixels to a PNG at `path` (written atomically).
    pub fn save(&self, path: &Path, width: u32, height: u32) -> anyhow::Result<()> {
        let rgb = self
            .render(width, height)
            .map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))?;
        let bytes = png_of(&rgb, width, height)
            .map_err(|e| anyhow::anyhow!("encoding {}: {e}", path.display()))?;
        atomic_fs::write_atomic(path, &bytes)
    }

    /// The plot as RGB pixels, row-major.
    fn render(&self, width: u32, height: u32) -> Result<Vec<u8>, Box<dyn std::error::Error>> {
        register_font();
        let mut buf = vec![255u8; (width * height * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
            root.fill(&WHITE)?;
            // Room under the lines for the strip of spans, in data units.
            let strip = if self.spans.is_empty() {
                0.0
            } else {
                0.2 * (self.y.end - self.y.start)
            };
            let y = (self.y.start - strip)..self.y.end;
            let x = self.x.start..self.x.end.max(self.x.start + 1e-9);
            let mut chart = ChartBuilder::on(&root)
                .caption(&self.title, (FAMILY, 18))
                .margin(10)
                .x_label_area_size(36)
                .y_label_area_size(56)
                .build_cartesian_2d(x, y.clone())?;
            let (log10_y, y0) = (self.log10_y, self.y.start);
            let y_ticks = move |v: &f64| {
                // The strip of spans below the data range has no values.
                if *v < y0 - 1e-9 {
                    String::new()
                } else if log10_y {
                    format!("{:.3}", 10f64.powf(*v))
                } else {
                    format!("{v:.2}")
                }
            };
            chart
                .configure_mesh()
                .x_desc(&self.x_label)
                .y_desc(&self.y_label)
                .x_label_formatter(&|v| format!("{v:.0}"))
                .y_label_formatter(&y_ticks)
                .label_style((FAMILY, 12))
                .axis_desc_style((FAMILY, 13))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()?;
            for s in &self.series {
                let color = s.color;
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().copied(),
                        color.stroke_width(2),
                    ))?
                    .label(&s.name)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                    });
            }
            if !self.spans.is_empty() {
                let (lo, hi) = (self.y.start - 0.95 * strip, self.y.start - 0.55 * strip);
                chart.draw_series(
                    self.spans
                        .iter()
                        .map(|&(x0, x1, c)| Rectangle::new([(x0, lo), (x1, hi)], c.filled())),
                )?;
                chart.draw_series(std::iter::once(Text::new(
                    self.spans_label.clone(),
                    (self.x.start, self.y.start - 0.08 * strip),
                    (FAMILY, 11),
                )))?;
            }
            for (x, label) in &self.marks {
                let dashes = (0..20).map(|i| {
                    let f = |j: f64| y.start + (y.end - y.start) * j / 20.0;
                    PathElement::new(
                        vec![(*x, f(i as f64)), (*x, f(i as f64 + 0.5))],
                        BLACK.stroke_width(1),
                    )
                });
                chart.draw_series(dashes)?;
                chart.draw_series(std::iter::once(Text::new(
                    label.clone(),
                    (*x, self.y.end),
                    (FAMILY, 11),
                )))?;
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font((FAMILY, 12))
                .draw()?;
            root.present()?;
        }
        Ok(buf)
    }
}

/// An RGB image `width × height` (row-major) as PNG bytes.
fn png_of(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, png::EncodingError> {
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plot_draws_its_lines_text_and_spans() {
        let mut p = LinePlot::new("t", "step", "ρ", 0.0..10.0, 0.0..1.0);
        p.series("a", vec![(0.0, 0.0), (10.0, 1.0)], PALETTE[0]);
        p.spans = vec![(0.0, 5.0, PALETTE[1])];
        p.marks = vec![(3.0, "drop".into())];
        p.spans_label = "chosen".into();
        let img = p.render(400, 240).unwrap();
        let pixels = || img.chunks_exact(3);
        let has = |c: RGBColor| pixels().any(|px| px == [c.0, c.1, c.2]);
        assert!(has(PALETTE[0]), "the line is drawn");
        assert!(has(PALETTE[1]), "the span is drawn");
        // Text is anti-aliased: grey pixels that are neither white, black nor a palette colour.
        let grey = pixels()
            .filter(|px| px[0] == px[1] && px[1] == px[2] && px[0] > 40 && px[0] < 200)
            .count();
        assert!(grey > 50, "labels are drawn ({grey} grey pixels)");
        // The PNG holds the same pixels.
        let png = png_of(&img, 400, 240).unwrap();
        let mut reader = png::Decoder::new(std::io::Cursor::new(png))
            .read_info()
            .unwrap();
        let mut back = vec![0; reader.output_buffer_size().unwrap()];
        reader.next_frame(&mut back).unwrap();
        assert_eq!(back, img);
    }
}
