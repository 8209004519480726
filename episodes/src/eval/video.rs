//! Episode animations for `report.html`: at every inference, what the model saw (both
//! camera views, height as brightness, the class mask as colour, scaled up) with the step,
//! the skill ProGSS chose and each skill's ρ against its θ drawn under them, written as
//! an animated GIF (the `gif` crate) on a fixed palette, so that encoding is a table
//! look-up rather than a per-frame colour quantisation.
//!
//! An episode only keeps what each frame shows (its two images and the inference, 12 KB);
//! the frames are drawn and encoded when the animation is written, which `eval` does on a
//! thread of its own, off the episode's path.

use std::collections::HashMap;
use std::path::Path;

use plotters::prelude::*;

use crate::cell::{HEIGHT, Image, WIDTH, class};
use crate::episode::{Inference, Seen};
use crate::plot::{FAMILY, PALETTE, register_font};

/// Camera pixels per image pixel.
const SCALE: usize = 4;
const GAP: usize = 8;
const VIEW_W: usize = WIDTH * SCALE;
const VIEW_H: usize = HEIGHT * SCALE;
pub const FRAME_W: usize = 2 * VIEW_W + GAP;
const LINE: usize = 16;

/// The frames of one episode, kept as what they show and drawn when written.
pub struct EpisodeVideo {
    skills: Vec<String>,
    thresholds: Vec<f32>,
    title: String,
    height: usize,
    shots: Vec<Shot>,
}

/// What one frame shows.
struct Shot {
    pick: Image,
    pack: Image,
    inference: Inference,
    /// What the world did by then (`eval --disturb`), said on the frame.
    disturbed: Option<String>,
}

/// Levels of brightness per mask class in the palette.
const LEVELS: usize = 48;
const CLASSES: [(u8, [f32; 3]); 3] = [
    (class::BACKGROUND, [1.0, 1.0, 1.0]),
    (class::OBJECT, [1.0, 0.62, 0.2]),
    (class::TOOL, [0.35, 0.6, 1.0]),
];

fn class_tint(c: u8) -> (usize, [f32; 3]) {
    CLASSES
        .iter()
        .enumerate()
        .find(|(_, (k, _))| *k == c)
        .map(|(i, (_, t))| (i, *t))
        .unwrap_or((0, CLASSES[0].1))
}

fn level_rgb(tint: [f32; 3], level: usize) -> [u8; 3] {
    // Brightness from 0.2 (the floor) to 1 (the camera's ceiling).
    let v = 0.2 + 0.8 * level as f32 / (LEVELS - 1) as f32;
    tint.map(|t| (t * v * 255.0).round() as u8)
}

/// The fixed palette: the camera ramps first, then greys for text, then the skill colours.
fn palette() -> Vec<[u8; 3]> {
    let mut p = Vec::with_capacity(256);
    for (_, tint) in CLASSES {
        for l in 0..LEVELS {
            p.push(level_rgb(tint, l));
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

impl EpisodeVideo {
    pub fn new(skills: Vec<String>, thresholds: Vec<f32>, title: String) -> EpisodeVideo {
        let height = VIEW_H + LINE * (2 + skills.len()) + 6;
        EpisodeVideo {
            skills,
            thresholds,
            title,
            height,
            shots: Vec::new(),
        }
    }

    pub fn frames(&self) -> usize {
        self.shots.len()
    }

    /// Keep one frame's content.
    pub fn push(&mut self, seen: &Seen) {
        self.shots.push(Shot {
            pick: seen.pick.clone(),
            pack: seen.pack.clone(),
            inference: seen.inference.clone(),
            disturbed: seen.disturbed.and_then(|d| {
                Some(format!(
                    "world changed: {} at step {}",
                    d.kind.name(),
                    d.step?
                ))
            }),
        });
    }

    /// Draw one frame, RGB.
    fn draw(&self, shot: &Shot) -> anyhow::Result<Vec<u8>> {
        let (w, h) = (FRAME_W, self.height);
        let mut rgb = vec![0u8; w * h * 3];
        for (k, img) in [&shot.pick, &shot.pack].into_iter().enumerate() {
            let x0 = k * (VIEW_W + GAP);
            for row in 0..HEIGHT {
                for col in 0..WIDTH {
                    let (_, tint) = class_tint(img.class_at(row, col));
                    let level = img.height_at(row, col) as usize * (LEVELS - 1) / 255;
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
        self.annotate(&mut rgb, &shot.inference, shot.disturbed.as_deref())?;
        Ok(rgb)
    }

    /// The text and bars under the views.
    fn annotate(&self, rgb: &mut [u8], inf: &Inference, note: Option<&str>) -> anyhow::Result<()> {
        register_font();
        let (w, h) = (FRAME_W as u32, self.height as u32);
        let root = BitMapBackend::with_buffer(rgb, (w, h)).into_drawing_area();
        let text = |s: &str, x: i32, y: i32, color: RGBColor| {
            root.draw(&Text::new(
                s.to_string(),
                (x, y),
                (FAMILY, 13).into_font().color(&color),
            ))
        };
        let top = VIEW_H as i32 + 4;
        let chosen = match (&inf.chosen, &inf.segment) {
            (Some(k), Some(s)) => format!("{k}/{s}"),
            (Some(k), None) => k.clone(),
            (None, _) if self.skills.is_empty() => "single head".into(),
            (None, _) => "all done".into(),
        };
        text(
            &format!("step {:>4}   running: {chosen}   {}", inf.step, self.title),
            4,
            top,
            WHITE,
        )
        .map_err(|e| anyhow::anyhow!("drawing a frame: {e}"))?;
        let bar_x = 80;
        let bar_w = FRAME_W as i32 - bar_x - 70;
        for (i, name) in self.skills.iter().enumerate() {
            let y = top + LINE as i32 * (i as i32 + 1) + 2;
            let color = PALETTE[i % PALETTE.len()];
            let rho = inf.progress.get(i).copied().unwrap_or(0.0).clamp(0.0, 1.0);
            let err = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing a frame: {e}");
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
        if let Some(note) = note {
            let y = top + LINE as i32 * (self.skills.len() as i32 + 1) + 2;
            text(note, 4, y, RGBColor(255, 220, 0))
                .map_err(|e| anyhow::anyhow!("drawing a frame: {e}"))?;
        }
        root.present()
            .map_err(|e| anyhow::anyhow!("drawing a frame: {e}"))?;
        Ok(())
    }

    /// Draw the frames and encode them as a looping GIF at `path` (written atomically);
    /// returns the number of frames.
    pub fn write(&self, path: &Path, frame_ms: u16) -> anyhow::Result<usize> {
        let frames = self.shots.iter().map(|s| self.draw(s));
        encode(frames, FRAME_W, self.height, path, frame_ms)
    }
}

/// RGB frames `w × h` as a looping GIF at `path` (written atomically); the number of
/// frames.
fn encode(
    frames: impl IntoIterator<Item = anyhow::Result<Vec<u8>>>,
    w: usize,
    h: usize,
    path: &Path,
    frame_ms: u16,
) -> anyhow::Result<usize> {
    let pal = palette();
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
    crate::fsutil::write_atomic(path, &bytes)?;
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
        let pal = palette();
        let video = EpisodeVideo::new(vec!["pick".into()], vec![0.9], "test".into());
        let (w, h) = (FRAME_W, video.height);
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
            encode(frames.iter().cloned().map(Ok), w, h, &path, 100).unwrap(),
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
        let p = palette();
        assert_eq!(p.len(), 256);
        for (_, tint) in CLASSES {
            assert!(p.contains(&level_rgb(tint, 0)) && p.contains(&level_rgb(tint, LEVELS - 1)));
        }
    }
}
