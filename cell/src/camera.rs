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
/// Rays start this high above the floor (where a depth camera's depths are measured from).
pub const EYE_HEIGHT: f32 = 1.0;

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

fn ray_at(tote: &ToteView, row: usize, col: usize) -> Ray {
    let [x, y] = pixel_center(tote, row, col);
    Ray::new(
        Vector::new(x, y, tote.center[2] + EYE_HEIGHT),
        Vector::new(0.0, 0.0, -1.0),
    )
}

/// Longest ray: from the eye to just below the floor.
const MAX_TOI: f32 = EYE_HEIGHT + 0.1;

fn set_hit(img: &mut Image, row: usize, col: usize, toi: f32, class: u8) {
    img.set(row, col, height_value(toi), class);
}

/// The height channel's value of a surface `depth` metres below the eye.
pub fn height_value(depth: f32) -> u8 {
    let height = (EYE_HEIGHT - depth).clamp(0.0, MAX_HEIGHT);
    (height / MAX_HEIGHT * 255.0).round() as u8
}

/// The class a ray's hit on collider `hit` gives its pixel.
fn class_of(h: super::world::Handles, hit: ColliderHandle) -> u8 {
    if hit == h.object {
        class::OBJECT
    } else if hit == h.cup || hit == h.rod {
        class::TOOL
    } else {
        class::BACKGROUND
    }
}

/// Every ray through the world's query pipeline (what `render` computed before it cached
/// the static cell; kept for the goal image and as the reference a test holds it to).
pub(crate) fn render_with(cell: &Cell, tote: &ToteView, filter: QueryFilter) -> Image {
    let h = cell.handles;
    let query = cell.world.query_pipeline_with_filter(filter);
    let mut img = Image::blank();
    for row in 0..HEIGHT {
        for col in 0..WIDTH {
            if let Some((hit, toi)) = query.cast_ray(&ray_at(tote, row, col), MAX_TOI, true) {
                set_hit(&mut img, row, col, toi, class_of(h, hit));
            }
        }
    }
    img
}

/// What the camera over `tote` sees, every ray cast through the whole world (what
/// [`render`] computed before it cached the static cell): the reference `render` is tested
/// against, pixel for pixel.
pub fn render_reference(cell: &Cell, tote: &ToteView) -> Image {
    render_with(cell, tote, QueryFilter::default())
}

/// The time of impact of each pixel's ray on the static cell (`None`: no hit).
pub(crate) struct Backdrop(Vec<Option<f32>>);

/// Whether a collider is part of the static cell: not the object, not the tool. (A query
/// filter excludes one collider at most, so the moving ones go by predicate.)
fn is_static(h: super::world::Handles) -> impl Fn(ColliderHandle, &Collider) -> bool {
    move |c, _| c != h.object && c != h.cup && c != h.rod
}

fn backdrop(cell: &Cell, tote: &ToteView) -> Backdrop {
    let is_static = is_static(cell.handles);
    let query = cell
        .world
        .query_pipeline_with_filter(QueryFilter::default().predicate(&is_static));
    let mut toi = Vec::with_capacity(HEIGHT * WIDTH);
    for row in 0..HEIGHT {
        for col in 0..WIDTH {
            toi.push(
                query
                    .cast_ray(&ray_at(tote, row, col), MAX_TOI, true)
                    .map(|(_, t)| t),
            );
        }
    }
    Backdrop(toi)
}

/// What the camera over `tote` (the pick tote's or the pack tote's) sees now, equal to
/// [`render_reference`] pixel for pixel: a ray that passes outside every moving collider's
/// leaf of the broad phase's tree meets only the static cell, whose hits are cached; every
/// other ray is cast through the whole world as the reference casts it. (Those leaves, not
/// the colliders' own boxes, decide: a leaf is fattened beyond its collider, and a cylinder's
/// cast can report a hit outside its own box, which the reference then shows.)
pub fn render(cell: &Cell, tote: &ToteView) -> Image {
    let g = cell.geometry();
    let which = usize::from(tote.center != g.pick_tote.center);
    let backdrops = cell
        .backdrop
        .get_or_init(|| [backdrop(cell, &g.pick_tote), backdrop(cell, &g.pack_tote)]);
    let mut best: Vec<Option<(f32, u8)>> = backdrops[which]
        .0
        .iter()
        .map(|t| t.map(|t| (t, class::BACKGROUND)))
        .collect();
    let h = cell.handles;
    let query = cell
        .world
        .query_pipeline_with_filter(QueryFilter::default());
    let mut near_moving = vec![false; HEIGHT * WIDTH];
    for handle in [h.object, h.cup, h.rod] {
        let Some(leaf) = query.bvh().leaf_node(handle.into_raw_parts().0) else {
            continue;
        };
        let aabb = leaf.aabb();
        // Pixels whose centre lies within the leaf's footprint (a pixel's ray is vertical),
        // and a pixel more on each side, so that no ray grazing its edge is missed.
        let col_of = |x: f32| (x - tote.center[0]) / PIXEL + WIDTH as f32 * 0.5 - 0.5;
        let row_of = |y: f32| (tote.center[1] - y) / PIXEL + HEIGHT as f32 * 0.5 - 0.5;
        let (c0, c1) = (
            col_of(aabb.mins.x).floor() - 1.0,
            col_of(aabb.maxs.x).ceil() + 1.0,
        );
        let (r0, r1) = (
            row_of(aabb.maxs.y).floor() - 1.0,
            row_of(aabb.mins.y).ceil() + 1.0,
        );
        if !(c1 >= 0.0 && r1 >= 0.0 && c0 <= (WIDTH - 1) as f32 && r0 <= (HEIGHT - 1) as f32) {
            continue;
        }
        let clamp = |v: f32, n: usize| (v.max(0.0) as usize).min(n - 1);
        for row in clamp(r0, HEIGHT)..=clamp(r1, HEIGHT) {
            for col in clamp(c0, WIDTH)..=clamp(c1, WIDTH) {
                near_moving[row * WIDTH + col] = true;
            }
        }
    }
    for (i, near) in near_moving.into_iter().enumerate() {
        if near {
            best[i] = query
                .cast_ray(&ray_at(tote, i / WIDTH, i % WIDTH), MAX_TOI, true)
                .map(|(hit, toi)| (toi, class_of(h, hit)));
        }
    }
    let mut img = Image::blank();
    for (i, hit) in best.into_iter().enumerate() {
        if let Some((toi, class)) = hit {
            set_hit(&mut img, i / WIDTH, i % WIDTH, toi, class);
        }
    }
    img
}

/// The goal image: the empty packing tote with a patch over the goal corner's quarter
/// (a blue patch in the paper; here its own class), independent of the object.
pub fn goal_image(cell: &Cell, corner: Corner) -> Image {
    let is_static = is_static(cell.handles);
    let tote = cell.geometry().pack_tote;
    let mut img = render_with(cell, &tote, QueryFilter::default().predicate(&is_static));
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
