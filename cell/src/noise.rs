//! What a real 3D camera does to the cell's exact images (`--camera-noise SPEC`): height
//! noise, pixels with no return, wrongly labelled pixels, a small fixed offset of the
//! camera, and an object mask whose boundary is eroded or dilated. One model, applied to
//! every rendered tote image of an episode wherever it is rendered (recorded
//! demonstrations, the model's observations), never to the goal image. Every draw comes
//! from the episode's seed, so a noisy episode is as reproducible as an exact one.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use skill_api::prelude::SplitMix;

use super::camera::{HEIGHT, Image, MAX_HEIGHT, WIDTH, class, neighbours4};

/// The noise of a camera; the default is the exact camera.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraNoise {
    /// Standard deviation of the height, millimetres.
    pub height_mm: f32,
    /// Chance a pixel has no return: height 0, background.
    pub dropout: f32,
    /// Chance a pixel's class is flipped between object and background or tool.
    pub flip: f32,
    /// Largest offset of the camera, whole pixels along each axis, drawn per episode.
    pub shift_px: u32,
    /// Largest erosion or dilation of the object mask's boundary, pixels, drawn per
    /// episode.
    pub edge_px: u32,
}

impl CameraNoise {
    pub const EXACT: CameraNoise = CameraNoise {
        height_mm: 0.0,
        dropout: 0.0,
        flip: 0.0,
        shift_px: 0,
        edge_px: 0,
    };

    /// `realistic`: what a structured-light or time-of-flight camera over a tote with an
    /// off-the-shelf segmentation gives, roughly.
    pub const REALISTIC: CameraNoise = CameraNoise {
        height_mm: 5.0,
        dropout: 0.03,
        flip: 0.005,
        shift_px: 1,
        edge_px: 1,
    };

    pub fn is_exact(&self) -> bool {
        *self == CameraNoise::EXACT
    }
}

impl FromStr for CameraNoise {
    type Err = String;

    /// A comma list of `height=MM`, `dropout=P`, `flip=Q`, `shift=PX`, `edge=PX`, or the
    /// preset `realistic` (later keys override it), or `none`.
    fn from_str(spec: &str) -> Result<CameraNoise, String> {
        let mut n = CameraNoise::EXACT;
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            match part {
                "realistic" => {
                    n = CameraNoise::REALISTIC;
                    continue;
                }
                "none" | "exact" => {
                    n = CameraNoise::EXACT;
                    continue;
                }
                _ => {}
            }
            let Some((key, value)) = part.split_once('=') else {
                return Err(format!(
                    "`{part}`: expected KEY=VALUE (height, dropout, flip, shift, edge) or `realistic`"
                ));
            };
            let number = value
                .parse::<f32>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("{key}={value}: not a number"))?;
            let chance = |what: &str| {
                if (0.0..=1.0).contains(&number) {
                    Ok(number)
                } else {
                    Err(format!(
                        "{key}={value}: {what} is a probability, from 0 to 1"
                    ))
                }
            };
            let pixels = || {
                if number >= 0.0 && number.fract() == 0.0 && number <= 10.0 {
                    Ok(number as u32)
                } else {
                    Err(format!(
                        "{key}={value}: a whole number of pixels from 0 to 10"
                    ))
                }
            };
            match key {
                "height" if number >= 0.0 => n.height_mm = number,
                "height" => return Err(format!("height={value}: a standard deviation is ≥ 0 mm")),
                "dropout" => n.dropout = chance("the share of pixels with no return")?,
                "flip" => n.flip = chance("the share of wrongly labelled pixels")?,
                "shift" => n.shift_px = pixels()?,
                "edge" => n.edge_px = pixels()?,
                _ => {
                    return Err(format!(
                        "`{key}`: unknown key (height, dropout, flip, shift, edge, or the preset realistic)"
                    ));
                }
            }
        }
        Ok(n)
    }
}

impl fmt::Display for CameraNoise {
    /// The canonical spec (`none` for the exact camera), which parses back to the same.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.is_exact() {
            return write!(f, "none");
        }
        write!(
            f,
            "height={},dropout={},flip={},shift={},edge={}",
            self.height_mm, self.dropout, self.flip, self.shift_px, self.edge_px
        )
    }
}

/// Which tote camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Camera {
    Pick,
    Pack,
}

/// One episode's cameras: the noise and what was drawn for the episode (each camera's
/// offset and boundary change).
#[derive(Clone, Debug)]
pub struct EpisodeCameras {
    noise: CameraNoise,
    seed: u64,
    /// Per camera: offset (rows, columns) and boundary change in pixels (< 0 erodes).
    draws: [(i32, i32, i32); 2],
}

impl EpisodeCameras {
    pub fn new(noise: CameraNoise, episode_seed: u64) -> EpisodeCameras {
        let mut rng = SplitMix::new(episode_seed ^ 0xCA3E_7A00_5EED_0001);
        let mut signed = |max: u32| -> i32 {
            if max == 0 {
                0
            } else {
                rng.index(2 * max as usize + 1) as i32 - max as i32
            }
        };
        let mut draw = || {
            (
                signed(noise.shift_px),
                signed(noise.shift_px),
                signed(noise.edge_px),
            )
        };
        let draws = [draw(), draw()];
        EpisodeCameras {
            noise,
            seed: episode_seed,
            draws,
        }
    }

    pub fn noise(&self) -> CameraNoise {
        self.noise
    }

    /// Degrade the exact image `img` from `camera` at cell step `step` as this camera would.
    pub fn apply(&self, camera: Camera, step: u64, img: &mut Image) {
        if self.noise.is_exact() {
            return;
        }
        let k = camera as usize;
        let (dy, dx, edge) = self.draws[k];
        let n = HEIGHT * WIDTH;
        let (mut h, mut c) = (img.data[..n].to_vec(), img.data[n..].to_vec());
        morph_object(&mut c, edge);
        if dy != 0 || dx != 0 {
            (h, c) = (
                shifted(&h, dy, dx, 0),
                shifted(&c, dy, dx, class::BACKGROUND),
            );
        }
        let mut rng = SplitMix::new(SplitMix::mix(
            self.seed
                ^ step.wrapping_mul(SplitMix::GOLDEN)
                ^ (k as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03),
        ));
        // Height units per millimetre.
        let per_mm = 255.0 / (MAX_HEIGHT * 1000.0);
        for i in 0..n {
            if self.noise.flip > 0.0 && rng.next_f32() < self.noise.flip {
                c[i] = if c[i] == class::OBJECT {
                    class::BACKGROUND
                } else {
                    class::OBJECT
                };
            }
            if self.noise.height_mm > 0.0 {
                let z = gaussian(&mut rng) * self.noise.height_mm * per_mm;
                h[i] = (h[i] as f32 + z).round().clamp(0.0, 255.0) as u8;
            }
            if self.noise.dropout > 0.0 && rng.next_f32() < self.noise.dropout {
                h[i] = 0;
                c[i] = class::BACKGROUND;
            }
        }
        img.data[..n].copy_from_slice(&h);
        img.data[n..].copy_from_slice(&c);
    }
}

/// A standard normal draw (Box–Muller).
fn gaussian(rng: &mut SplitMix) -> f32 {
    let u1 = rng.next_f32().max(1e-7);
    let u2 = rng.next_f32();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// The image content moved by `(dy, dx)` pixels, `fill` where nothing moved in.
fn shifted(src: &[u8], dy: i32, dx: i32, fill: u8) -> Vec<u8> {
    let mut out = vec![fill; src.len()];
    for row in 0..HEIGHT as i32 {
        for col in 0..WIDTH as i32 {
            let (r, c) = (row - dy, col - dx);
            if (0..HEIGHT as i32).contains(&r) && (0..WIDTH as i32).contains(&c) {
                out[(row * WIDTH as i32 + col) as usize] = src[(r * WIDTH as i32 + c) as usize];
            }
        }
    }
    out
}

/// Grow (`by > 0`) or shrink (`by < 0`) the object class by `|by|` pixels (4-neighbour
/// steps): a segmentation whose boundary sits a pixel out or in.
fn morph_object(c: &mut [u8], by: i32) {
    for _ in 0..by.unsigned_abs() {
        let before = c.to_vec();
        for i in 0..c.len() {
            let touches = |want_object: bool| {
                neighbours4(i)
                    .into_iter()
                    .flatten()
                    .any(|j| (before[j] == class::OBJECT) == want_object)
            };
            if by > 0 && before[i] == class::BACKGROUND && touches(true) {
                c[i] = class::OBJECT;
            } else if by < 0 && before[i] == class::OBJECT && touches(false) {
                c[i] = class::BACKGROUND;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_print_back() {
        let r: CameraNoise = "realistic".parse().unwrap();
        assert_eq!(r, CameraNoise::REALISTIC);
        assert_eq!(r.to_string().parse::<CameraNoise>().unwrap(), r);
        let f: CameraNoise = "flip=0.01".parse().unwrap();
        assert_eq!(f.flip, 0.01);
        assert_eq!("realistic,flip=0".parse::<CameraNoise>().unwrap().flip, 0.0);
        assert!("none".parse::<CameraNoise>().unwrap().is_exact());
        for (bad, named) in [
            ("blur=2", "`blur`"),
            ("flip=1.5", "flip=1.5"),
            ("dropout=-0.1", "dropout=-0.1"),
            ("height=-1", "height=-1"),
            ("shift=-1", "shift=-1"),
            ("edge=0.5", "edge=0.5"),
            ("height", "`height`"),
        ] {
            let e = bad.parse::<CameraNoise>().unwrap_err();
            assert!(e.contains(named), "{bad}: {e}");
        }
    }

    fn image_with_box() -> Image {
        let mut data = vec![0u8; Image::LEN];
        let n = HEIGHT * WIDTH;
        for row in 10..20 {
            for col in 20..40 {
                data[row * WIDTH + col] = 50;
                data[n + row * WIDTH + col] = class::OBJECT;
            }
        }
        Image { data }
    }

    #[test]
    fn noise_is_seeded_and_the_exact_camera_changes_nothing() {
        let exact = EpisodeCameras::new(CameraNoise::EXACT, 7);
        let mut img = image_with_box();
        exact.apply(Camera::Pick, 3, &mut img);
        assert_eq!(img, image_with_box());
        let cams = EpisodeCameras::new(CameraNoise::REALISTIC, 7);
        let (mut a, mut b) = (image_with_box(), image_with_box());
        cams.apply(Camera::Pick, 3, &mut a);
        EpisodeCameras::new(CameraNoise::REALISTIC, 7).apply(Camera::Pick, 3, &mut b);
        assert_eq!(
            a, b,
            "the same episode, step and camera give the same noise"
        );
        let mut c = image_with_box();
        cams.apply(Camera::Pick, 4, &mut c);
        assert_ne!(a, c, "another step draws other noise");
    }

    #[test]
    fn flips_label_about_the_asked_share_of_pixels() {
        let cams = EpisodeCameras::new("flip=0.05".parse().unwrap(), 1);
        let mut img = image_with_box();
        cams.apply(Camera::Pack, 0, &mut img);
        let n = HEIGHT * WIDTH;
        let changed = (0..n)
            .filter(|&i| img.data[n + i] != image_with_box().data[n + i])
            .count() as f32
            / n as f32;
        assert!((0.035..0.065).contains(&changed), "{changed}");
    }

    #[test]
    fn edges_grow_or_shrink_the_object_by_whole_pixels() {
        let count = |c: &[u8]| c.iter().filter(|&&v| v == class::OBJECT).count();
        let n = HEIGHT * WIDTH;
        let mut c = image_with_box().data[n..].to_vec();
        morph_object(&mut c, 1);
        assert_eq!(count(&c), 12 * 22 - 4);
        let mut c = image_with_box().data[n..].to_vec();
        morph_object(&mut c, -1);
        assert_eq!(count(&c), 8 * 18);
    }
}
