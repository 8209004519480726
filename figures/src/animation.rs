//! Animations of what a model saw: at every inference, both camera views (height as
//! brightness, the class mask as colour, scaled up) with the step, the skill that ran and
//! each skill's ρ against its θ drawn under them, written as an animated GIF (the `gif`
//! crate) on a fixed palette, so that encoding is a table look-up rather than a per-frame
//! colour quantisation.
//!
//! The caller hands over the camera's planes as bytes and says which class byte gets which
//! tint; this module does every per-pixel step (scaling, tinting, indexing, the changed
//! rectangle), which is why it lives in an optimised crate of its own.

use std::collections::HashMap;
use std::path::Path;

use plotters::prelude::*;

use crate::plot::{FAMILY, PALETTE, register_font};

/// Camera pixels per image pixel.
const SCALE: usize = 4;
const GAP: usize = 8;
const LINE: usize = 16;
/// Levels of brightness per mask class in the palette.
const LEVELS: usize = 48;

/// A mask class and its colour (RGB in 0–1, scaled by the pixel's height).
pub type Tint = (u8, [f32; 3]);

/// One camera view: its height and class planes, row-major, `width × height` each.
pub struct View<'a> {
    pub heights: &'a [u8],
    pub classes: &'a [u8],
}

/// What one frame shows.
pub struct Frame<'a> {
    pub views: [View<'a>; 2],
    pub step: u64,
    /// What ran, as the frame says it ("pick", "push/position", "all done").
    pub running: String,
    /// ρ per skill, in the order of [`Animation::new`]'s skills.
    pub progress: &'a [f32],
    /// A line under the bars (e.g. what the world did to the episode), drawn in yellow.
    pub note: Option<&'a str>,
}

/// The layout and palette of one episode's animation.
pub struct Animation {
    /// The camera's size in its pixels (width, height).
    camera: (usize, usize),
    tints: [Tint; 3],
    skills: Vec<String>,
    thresholds: Vec<f32>,
    title: String,
    width: usize,
    height: usize,
}

impl Animation {
    /// An animation of two `camera`-sized views; a pixel whose class is none of `tints`
    /// gets the first tint.
    pub fn new(
        camera: (usize, usize),
        tints: [Tint; 3],
        skills: Vec<String>,
        thresholds: Vec<f32>,
        title: String,
    ) -> Animation {
        let width = 2 * camera.0 * SCALE + GAP;
        let height = camera.1 * SCALE + LINE * (2 + skills.len()) + 6;
        Animation {
            camera,
            tints,
            skills,
            thresholds,
            title,
            width,
            height,
        }
    }

    /// Frame size in pixels (width, height).
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Draw the frames and encode them as a looping GIF at `path` (written atomically),
    /// each shown `frame_ms`; returns the number of frames.
    ///
    /// Not generic on purpose: a generic function is compiled in its caller's crate, at the
    /// caller's optimisation level, and these are the loops that must stay optimised.
    pub fn write(&self, frames: &[Frame], path: &Path, frame_ms: u16) -> anyhow::Result<usize> {
        let palette = palette(&self.tints);
        let frames = frames.iter().map(|f| self.draw(f));
        encode(&palette, frames, self.width, self.height, path, frame_ms)
    }

    fn tint_of(&self, class: u8) -> [f32; 3] {
        self.tints
            .iter()
            .find(|(k, _)| *k == class)
            .map_or(self.tints[0].1, |(_, t)| *t)
    }

    /// Draw one frame, RGB.
    fn draw(&self, frame: &Frame) -> anyhow::Result<Vec<u8>> {
        let (w, h) = (self.width, self.height);
        let (cam_w, cam_h) = self.camera;
        let mut rgb = vec![0u8; w * h * 3];
        for (k, view) in frame.views.iter().enumerate() {
            anyhow::ensure!(
                view.heights.len() == cam_w * cam_h && view.classes.len() == cam_w * cam_h,
                "a view of {} and {} bytes is not a {cam_w}×{cam_h} camera's",
                view.heights.len(),
                view.classes.len()
            );
            let x0 = k * (cam_w * SCALE + GAP);
            for row in 0..cam_h {
                for col in 0..cam_w {
                    let at = row * cam_w + col;
                    let tint = self.tint_of(view.classes[at]);
                    let level = view.heights[at] as usize * (LEVELS - 1) / 255;
                    let c = level_rgb(tint, level);
                    for dy in 0..SCALE {
                        let y = row * SCALE + dy;
                        let at = (y * w + x0 + col * SCALE) * 3;
                        for dx in 0..SCALE {
                            rgb[at + dx * 3..at + dx * 3 + 3].copy_from_slice(&c);
                        }
                    }
                }
            }
        }
        self.annotate(&mut rgb, frame)?;
        Ok(rgb)
    }

    /// The text and bars under the views.
    fn annotate(&self, rgb: &mut [u8], frame: &Frame) -> anyhow::Result<()> {
        register_font();
        let (w, h) = (self.width as u32, self.height as u32);
        let root = BitMapBackend::with_buffer(rgb, (w, h)).into_drawing_area();
        let text = |s: &str, x: i32, y: i32, color: RGBColor| {
            root.draw(&Text::new(
                s.to_string(),
                (x, y),
                (FAMILY, 13).into_font().color(&color),
            ))
        };
        let err = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing a frame: {e}");
        let top = (self.camera.1 * SCALE) as i32 + 4;
        text(
            &format!(
                "step {:>4}   running: {}   {}",
                frame.step, frame.running, self.title
            ),
            4,
            top,
            WHITE,
        )
        .map_err(err)?;
        let bar_x = 80;
        let bar_w = self.width as i32 - bar_x - 70;
        for (i, name) in self.skills.iter().enumerate() {
            let y = top + LINE as i32 * (i as i32 + 1) + 2;
            let color = PALETTE[i % PALETTE.len()];
            let rho = frame
                .progress
                .get(i)
                .copied()
                .unwrap_or(0.0)
                .clamp(0.0, 1.0);
            text(name, 4, y, color).map_err(err)?;
            root.draw(&Rectangle::new(
                [(bar_x, y + 1), (bar_x + bar_w, y + 11)],
                RGBColor(60, 60, 60).filled(),
            ))
            .map_err(err)?;
            root.draw(&Rectangle::new(
                [
                    (bar_x, y + 1),
                    (bar_x + (rho * bar_w as f32) as i32, y + 11),
                ],
                color.filled(),
            ))
            .map_err(err)?;
            if let Some(&theta) = self.thresholds.get(i) {
                let x = bar_x + (theta * bar_w as f32) as i32;
                root.draw(&Rectangle::new(
                    [(x, y - 1), (x + 1, y + 13)],
                    WHITE.filled(),
                ))
                .map_err(err)?;
            }
            text(&format!("ρ {rho:.2}"), bar_x + bar_w + 8, y, WHITE).map_err(err)?;
        }
        if let Some(note) = frame.note {
            let y = top + LINE as i32 * (self.skills.len() as i32 + 1) + 2;
            text(note, 4, y, RGBColor(255, 220, 0)).map_err(err)?;
        }
        root.present().map_err(err)?;
        Ok(())
    }
}

fn level_rgb(tint: [f32; 3], level: usize) -> [u8; 3] {
    // Brightness from 0.2 (the floor) to 1 (the camera's ceiling).
    let v = 0.2 + 0.8 * level as f32 / (LEVELS - 1) as f32;
    tint.map(|t| (t * v * 255.0).round() as u8)
}

/// The fixed palette: the camera ramps first, then greys for text, then the skill colours.
fn palette(tints: &[Tint; 3]) -> Vec<[u8; 3]> {
    let mut p = Vec::with_capacity(256);
    for (_, tint) in tints {
        for l in 0..LEVELS {
            p.push(level_rgb(*tint, l));
        }
    }
    for g in 0..(256 - p.len() - PALETTE.len()) {
        let v = (g * 255 / (256 - 3 * LEVELS - PALETTE.len() - 1)) as u8;
        p.push([v, v, v]);
    }
    for c in PALETTE {
        p.push([c.0, c.1, c.2]);
    }
    p
}

/// RGB frames `w × h` as a looping GIF on `pal` at `path` (written atomically); the number
/// of frames.
fn encode(
    pal: &[[u8; 3]],
    frames: impl IntoIterator<Item = anyhow::Result<Vec<u8>>>,
    w: usize,
    h: usize,
    path: &Path,
    frame_ms: u16,
) -> anyhow::Result<usize> {
    let flat: Vec<u8> = pal.iter().flatten().copied().collect();
    let mut nearest: HashMap<[u8; 3], u8> = HashMap::new();
    // Runs of one colour are the rule: the last pixel's index first, then the map.
    let mut last: Option<([u8; 3], u8)> = None;
    let mut index = |c: [u8; 3]| -> u8 {
        if let Some((l, i)) = last
            && l == c
        {
            return i;
        }
        let i = *nearest.entry(c).or_insert_with(|| {
            let d = |p: &[u8; 3]| {
                (0..3)
                    .map(|i| (p[i] as i32 - c[i] as i32).pow(2))
                    .sum::<i32>()
            };
            (0..pal.len()).min_by_key(|&i| d(&pal[i])).unwrap_or(0) as u8
        });
        last = Some((c, i));
        i
    };
    let mut bytes = Vec::new();
    let mut count = 0;
    {
        let mut enc = gif::Encoder::new(&mut bytes, w as u16, h as u16, &flat)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        enc.set_repeat(gif::Repeat::Infinite)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        // Consecutive frames differ in the moving parts of the views and in the text, so
        // each frame after the first is only the rectangle that changed, drawn over the
        // last (`Keep`): the same animation, a fraction of the pixels to compress.
        let mut previous: Option<Vec<u8>> = None;
        for rgb in frames {
            let rgb = rgb?;
            let indexed: Vec<u8> = rgb
                .chunks_exact(3)
                .map(|p| index([p[0], p[1], p[2]]))
                .collect();
            let (x0, y0, x1, y1) = match &previous {
                None => (0, 0, w, h),
                Some(p) => changed(p, &indexed, w, h),
            };
            let sub: Vec<u8> = (y0..y1)
                .flat_map(|y| indexed[y * w + x0..y * w + x1].iter().copied())
                .collect();
            let mut frame =
                gif::Frame::from_indexed_pixels((x1 - x0) as u16, (y1 - y0) as u16, sub, None);
            frame.left = x0 as u16;
            frame.top = y0 as u16;
            frame.dispose = gif::DisposalMethod::Keep;
            frame.delay = frame_ms / 10;
            enc.write_frame(&frame)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            previous = Some(indexed);
            count += 1;
        }
    }
    atomic_fs::write_atomic(path, &bytes)?;
    Ok(count)
}

/// The rectangle `(x0, y0, x1, y1)` (ends excluded) holding every pixel where `b` differs
/// from `a`, both `w × h`; one pixel at the origin when none does (a frame still has to say
/// how long it shows).
fn changed(a: &[u8], b: &[u8], w: usize, h: usize) -> (usize, usize, usize, usize) {
    let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
    for y in 0..h {
        let (ra, rb) = (&a[y * w..(y + 1) * w], &b[y * w..(y + 1) * w]);
        if ra == rb {
            continue;
        }
        let first = ra
            .iter()
            .zip(rb)
            .position(|(p, q)| p != q)
            .expect("rows differ");
        let end = w - ra
            .iter()
            .rev()
            .zip(rb.iter().rev())
            .position(|(p, q)| p != q)
            .expect("rows differ");
        (x0, x1) = (x0.min(first), x1.max(end));
        (y0, y1) = (y0.min(y), y + 1);
    }
    if x1 == 0 {
        (0, 0, 1, 1)
    } else {
        (x0, y0, x1, y1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINTS: [Tint; 3] = [
        (0, [1.0, 1.0, 1.0]),
        (1, [1.0, 0.62, 0.2]),
        (2, [0.35, 0.6, 1.0]),
    ];

    #[test]
    fn the_changed_rectangle_holds_every_difference() {
        let (w, h) = (7, 5);
        let a = vec![0u8; w * h];
        let mut b = a.clone();
        assert_eq!(changed(&a, &b, w, h), (0, 0, 1, 1));
        b[w + 5] = 1;
        b[3 * w + 2] = 1;
        assert_eq!(changed(&a, &b, w, h), (2, 1, 6, 4));
    }

    #[test]
    fn the_gif_shows_every_frame_as_drawn() {
        // Frames of palette colours: a background, a block that moves, one frame unchanged.
        let pal = palette(&TINTS);
        let animation = Animation::new(
            (60, 48),
            TINTS,
            vec!["pick".into()],
            vec![0.9],
            "test".into(),
        );
        let (w, h) = animation.size();
        let mut frames = Vec::new();
        for (i, x) in [10usize, 30, 30, 200].into_iter().enumerate() {
            let mut rgb = vec![0u8; w * h * 3];
            for (p, px) in rgb.chunks_exact_mut(3).enumerate() {
                let inside = (x..x + 20).contains(&(p % w)) && (40..60).contains(&(p / w));
                px.copy_from_slice(&pal[if inside { 5 + i } else { 100 }]);
            }
            frames.push(rgb);
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.gif");
        assert_eq!(
            encode(&pal, frames.iter().cloned().map(Ok), w, h, &path, 100).unwrap(),
            4
        );
        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::Indexed);
        let mut decoder = options
            .read_info(std::fs::File::open(&path).unwrap())
            .unwrap();
        let mut canvas = vec![0u8; w * h];
        let mut shown = 0;
        while let Some(f) = decoder.read_next_frame().unwrap() {
            let (left, top, fw) = (f.left as usize, f.top as usize, f.width as usize);
            for (k, &c) in f.buffer.iter().enumerate() {
                canvas[(top + k / fw) * w + left + k % fw] = c;
            }
            let expected: Vec<u8> = frames[shown]
                .chunks_exact(3)
                .map(|p| pal.iter().position(|q| q == p).unwrap() as u8)
                .collect();
            assert!(canvas == expected, "frame {shown} differs");
            shown += 1;
        }
        assert_eq!(shown, 4);
    }

    #[test]
    fn the_palette_is_full_and_holds_every_camera_level() {
        let p = palette(&TINTS);
        assert_eq!(p.len(), 256);
        for (_, tint) in TINTS {
            assert!(p.contains(&level_rgb(tint, 0)) && p.contains(&level_rgb(tint, LEVELS - 1)));
        }
    }

    #[test]
    fn a_view_of_the_wrong_size_is_refused() {
        let animation = Animation::new((4, 3), TINTS, vec![], vec![], "test".into());
        let short = [0u8; 11];
        let frame = Frame {
            views: [
                View {
                    heights: &short,
                    classes: &short,
                },
                View {
                    heights: &short,
                    classes: &short,
                },
            ],
            step: 0,
            running: "single head".into(),
            progress: &[],
            note: None,
        };
        let dir = tempfile::tempdir().unwrap();
        let err = animation
            .write(&[frame], &dir.path().join("v.gif"), 100)
            .unwrap_err();
        assert!(err.to_string().contains("4×3"), "{err}");
    }
}
