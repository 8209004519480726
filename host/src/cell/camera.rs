//! Top-down cameras over each tote, rendered by ray casts.
//!
//! Each camera is orthographic, looking straight down at one tote, and gives two channels
//! per pixel: the height of the first surface hit and a class mask. That is what a 3D
//! camera over a tote gives a suction robot, and it is cheap enough to render every step.

use rapier3d::prelude::*;
use skill_api::{Corner, ToteView};

use super::world::Cell;

/// Image width in pixels (along +x).
pub const WIDTH: usize = 60;
/// Image height in pixels (along -y: row 0 is the `+y` edge, the image's top).
pub const HEIGHT: usize = 48;
/// Channels: height, class mask.
pub const CHANNELS: usize = 2;
/// Size of one pixel on the floor, metres.
pub const PIXEL: f32 = 0.009;
/// Height that maps to 255 in the height channel, metres above the tote floor.
pub const MAX_HEIGHT: f32 = 0.4;
/// Rays start this high above the floor.
const EYE_HEIGHT: f32 = 1.0;

/// Values of the class mask.
pub mod class {
    pub const BACKGROUND: u8 = 0;
    pub const OBJECT: u8 = 1;
    pub const TOOL: u8 = 2;
    /// The goal patch, in goal images only.
    pub const GOAL: u8 = 3;
}

/// One camera image, `CHANNELS × HEIGHT × WIDTH`, channel-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub data: Vec<u8>,
}

impl Image {
    pub const LEN: usize = CHANNELS * HEIGHT * WIDTH;

    fn blank() -> Image {
        Image {
            data: vec![0; Image::LEN],
        }
    }

    pub fn height_at(&self, row: usize, col: usize) -> u8 {
        self.data[row * WIDTH + col]
    }

    pub fn class_at(&self, row: usize, col: usize) -> u8 {
        self.data[HEIGHT * WIDTH + row * WIDTH + col]
    }

    fn set(&mut self, row: usize, col: usize, height: u8, class: u8) {
        self.data[row * WIDTH + col] = height;
        self.data[HEIGHT * WIDTH + row * WIDTH + col] = class;
    }
}

/// The 4-neighbours (up, down, left, right) of pixel `i` (`row * WIDTH + col`) of an
/// image channel, where they exist.
pub fn neighbours4(i: usize) -> [Option<usize>; 4] {
    let (row, col) = (i / WIDTH, i % WIDTH);
    [
        (row > 0).then(|| i - WIDTH),
        (row + 1 < HEIGHT).then(|| i + WIDTH),
        (col > 0).then(|| i - 1),
        (col + 1 < WIDTH).then(|| i + 1),
    ]
}

/// Floor position of the centre of pixel `(row, col)` of the camera over `tote`.
pub fn pixel_center(tote: &ToteView, row: usize, col: usize) -> [f32; 2] {
    let x = tote.center[0] + (col as f32 + 0.5 - WIDTH as f32 * 0.5) * PIXEL;
    let y = tote.center[1] - (row as f32 + 0.5 - HEIGHT as f32 * 0.5) * PIXEL;
    [x, y]
}

fn render_with(cell: &Cell, tote: &ToteView, filter: QueryFilter) -> Image {
    let h = cell.handles;
    let query = cell.world.query_pipeline_with_filter(filter);
    let mut img = Image::blank();
    let floor = tote.center[2];
    for row in 0..HEIGHT {
        for col in 0..WIDTH {
            let [x, y] = pixel_center(tote, row, col);
            let ray = Ray::new(
                Vector::new(x, y, floor + EYE_HEIGHT),
                Vector::new(0.0, 0.0, -1.0),
            );
            if let Some((hit, toi)) = query.cast_ray(&ray, EYE_HEIGHT + 0.1, true) {
                let height = (EYE_HEIGHT - toi).clamp(0.0, MAX_HEIGHT);
                let class = if hit == h.object {
                    class::OBJECT
                } else if hit == h.cup || hit == h.rod {
                    class::TOOL
                } else {
                    class::BACKGROUND
                };
                img.set(row, col, (height / MAX_HEIGHT * 255.0).round() as u8, class);
            }
        }
    }
    img
}

/// What the camera over `tote` sees now.
pub fn render(cell: &Cell, tote: &ToteView) -> Image {
    render_with(cell, tote, QueryFilter::default())
}

/// The goal image: the empty packing tote with a patch over the goal corner's quarter
/// (a blue patch in the paper; here its own class), independent of the object.
pub fn goal_image(cell: &Cell, corner: Corner) -> Image {
    let h = cell.handles;
    let filter = QueryFilter::default()
        .exclude_collider(h.object)
        .exclude_collider(h.cup)
        .exclude_collider(h.rod);
    let tote = cell.geometry().pack_tote;
    let mut img = render_with(cell, &tote, filter);
    let [cx, cy] = tote.corner(corner);
    let patch = 0.1;
    for row in 0..HEIGHT {
        for col in 0..WIDTH {
            let [x, y] = pixel_center(&tote, row, col);
            if (x - cx).abs() < patch
                && (y - cy).abs() < patch
                && tote.contains_xy([x, y, 0.0], 0.0)
            {
                let height = img.height_at(row, col);
                img.set(row, col, height, class::GOAL);
            }
        }
    }
    img
}
