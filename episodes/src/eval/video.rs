//! Episode animations for `report.html`: at every inference, what the model saw (both
//! camera views) with the step, the skill ProGSS chose and each skill's ρ against its θ,
//! drawn and encoded by `figures::animation`.
//!
//! An episode only keeps what each frame shows (its two images and the inference, 12 KB);
//! the frames are drawn and encoded when the animation is written, which `eval` does on a
//! thread of its own, off the episode's path.

use std::path::Path;

use figures::animation::{Animation, Frame, Tint, View};

use crate::cell::{HEIGHT, Image, WIDTH, class};
use crate::episode::{Inference, Seen};

/// The mask classes' colours: white ground, orange object, blue tool.
const TINTS: [Tint; 3] = [
    (class::BACKGROUND, [1.0, 1.0, 1.0]),
    (class::OBJECT, [1.0, 0.62, 0.2]),
    (class::TOOL, [0.35, 0.6, 1.0]),
];

/// The frames of one episode, kept as what they show and drawn when written.
pub struct EpisodeVideo {
    animation: Animation,
    single_head: bool,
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

/// A camera image's two planes as a view of the animation.
fn view(img: &Image) -> View<'_> {
    let (heights, classes) = img.data.split_at(HEIGHT * WIDTH);
    View {
        heights,
        classes: &classes[..HEIGHT * WIDTH],
    }
}

impl EpisodeVideo {
    pub fn new(skills: Vec<String>, thresholds: Vec<f32>, title: String) -> EpisodeVideo {
        EpisodeVideo {
            single_head: skills.is_empty(),
            animation: Animation::new((WIDTH, HEIGHT), TINTS, skills, thresholds, title),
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

    /// Draw the frames and encode them as a looping GIF at `path` (written atomically);
    /// returns the number of frames.
    pub fn write(&self, path: &Path, frame_ms: u16) -> anyhow::Result<usize> {
        let frames: Vec<Frame> = self
            .shots
            .iter()
            .map(|shot| {
                let inf = &shot.inference;
                let running = match (&inf.chosen, &inf.segment) {
                    (Some(k), Some(s)) => format!("{k}/{s}"),
                    (Some(k), None) => k.clone(),
                    (None, _) if self.single_head => "single head".into(),
                    (None, _) => "all done".into(),
                };
                Frame {
                    views: [view(&shot.pick), view(&shot.pack)],
                    step: inf.step,
                    running,
                    progress: &inf.progress,
                    note: shot.disturbed.as_deref(),
                }
            })
            .collect();
        self.animation.write(&frames, path, frame_ms)
    }
}
