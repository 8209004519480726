//! What the policy makes of a camera image before the model reads it. A real camera's
//! segmentation labels a few pixels wrongly, and the model's object-cloud token reads the
//! object's moments and outermost pixels off the mask, where one stray pixel far from the
//! object moves both. So the object mask is cleaned first, with rules that leave an exact
//! render of a convex object unchanged:
//!
//! - object specks of fewer than [`SPECK`] 4-connected pixels are background (a flipped
//!   pixel, or two side by side, is a speck), their height kept, unless they touch the
//!   tool: the rod and the cup split the object's visible pixels, and what shows beside
//!   them is object (an object entering the view, one or two pixels at the image's edge,
//!   is taken for a speck: 1 exact render in 1 344 changes so, `tests/tests/integration/perception.rs`);
//! - a background pixel between two object pixels (left and right, or above and below) is
//!   object: a convex object's pixels in a row or a column are one run, so such a pixel is a
//!   hole a camera left (a flipped label, or no return, whose height is then taken from its
//!   object neighbours).
//!
//! - the mask's boundary is set by the height image, by one pixel: an object pixel on the
//!   boundary that lies on the floor (below [`MIN_OBJECT_MM`]) is background, and a
//!   background pixel beside the object, away from the image's edge where the tote walls
//!   are, whose height is the object's neighbouring height (within [`SIMILAR_MM`]) is
//!   object. A segmentation that sits a pixel out or in moves the outermost pixels by 9 mm
//!   and the area by a third; the heights do not move with it.
//!
//! Every image the closed loop's model reads goes through [`clean`], and so does every
//! training sample of a dataset recorded through a noisy camera (datasets keep what the
//! camera saw), so training and acting see the same.

use crate::{HEIGHT, Image, WIDTH, class, neighbours4};

/// Object components smaller than this many pixels are specks.
pub const SPECK: usize = 3;
/// Below this height a boundary pixel is floor, not object (the thinnest object is 60 mm).
pub const MIN_OBJECT_MM: f32 = 15.0;
/// A background pixel this close in height to its object neighbour is object.
pub const SIMILAR_MM: f32 = 25.0;
/// Pixels this near the image's edge see the tote walls' tops.
const WALL_BORDER: usize = 3;

/// Height units of the image per millimetre.
fn units(mm: f32) -> f32 {
    mm * 255.0 / (crate::MAX_HEIGHT * 1000.0)
}

/// Clean the class mask (and the holes' heights) of `img` in place.
pub fn clean(img: &mut Image) {
    let n = HEIGHT * WIDTH;
    let (heights, classes) = img.data.split_at_mut(n);
    remove_specks(classes);
    fill_holes(heights, classes);
    boundary_from_heights(heights, classes);
}

fn boundary_from_heights(h: &[u8], c: &mut [u8]) {
    let (floor, similar) = (units(MIN_OBJECT_MM), units(SIMILAR_MM));
    let before = c.to_vec();
    for i in 0..c.len() {
        // The cheap tests first: most pixels are not object, or stand above the floor.
        if before[i] != class::OBJECT || (h[i] as f32) >= floor {
            continue;
        }
        let on_boundary = neighbours4(i)
            .into_iter()
            .flatten()
            .any(|j| before[j] == class::BACKGROUND);
        if on_boundary {
            c[i] = class::BACKGROUND;
        }
    }
    let trimmed = c.to_vec();
    for i in 0..c.len() {
        let (row, col) = (i / WIDTH, i % WIDTH);
        let inside = (WALL_BORDER..HEIGHT - WALL_BORDER).contains(&row)
            && (WALL_BORDER..WIDTH - WALL_BORDER).contains(&col);
        if trimmed[i] != class::BACKGROUND || !inside || (h[i] as f32) < floor {
            continue;
        }
        let like_object = neighbours4(i)
            .into_iter()
            .flatten()
            .any(|j| trimmed[j] == class::OBJECT && (h[i] as f32 - h[j] as f32).abs() <= similar);
        if like_object {
            c[i] = class::OBJECT;
        }
    }
}

fn remove_specks(c: &mut [u8]) {
    let mut seen = vec![false; c.len()];
    let mut stack = Vec::new();
    let mut component = Vec::new();
    let mut touches_tool;
    for start in 0..c.len() {
        if seen[start] || c[start] != class::OBJECT {
            continue;
        }
        component.clear();
        touches_tool = false;
        stack.push(start);
        seen[start] = true;
        while let Some(i) = stack.pop() {
            component.push(i);
            for j in neighbours4(i).into_iter().flatten() {
                touches_tool |= c[j] == class::TOOL;
                if !seen[j] && c[j] == class::OBJECT {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        if component.len() < SPECK && !touches_tool {
            for &i in &component {
                c[i] = class::BACKGROUND;
            }
        }
    }
}

fn fill_holes(h: &mut [u8], c: &mut [u8]) {
    let before = c.to_vec();
    let object = |i: usize| before[i] == class::OBJECT;
    for row in 0..HEIGHT {
        for col in 0..WIDTH {
            let i = row * WIDTH + col;
            if before[i] != class::BACKGROUND {
                continue;
            }
            let across = col > 0 && col + 1 < WIDTH && object(i - 1) && object(i + 1);
            let along = row > 0 && row + 1 < HEIGHT && object(i - WIDTH) && object(i + WIDTH);
            if !(across || along) {
                continue;
            }
            c[i] = class::OBJECT;
            if h[i] == 0 {
                // No return: the object's height here is its neighbours'.
                let pair = if across {
                    [i - 1, i + 1]
                } else {
                    [i - WIDTH, i + WIDTH]
                };
                h[i] = ((h[pair[0]] as u16 + h[pair[1]] as u16) / 2) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxed(rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) -> Image {
        let mut data = vec![0u8; Image::LEN];
        let n = HEIGHT * WIDTH;
        for row in rows {
            for col in cols.clone() {
                data[row * WIDTH + col] = 60;
                data[n + row * WIDTH + col] = class::OBJECT;
            }
        }
        Image { data }
    }

    #[test]
    fn specks_go_holes_fill_and_a_clean_box_stays() {
        let clean_box = boxed(10..20, 20..40);
        let mut img = clean_box.clone();
        clean(&mut img);
        assert_eq!(img, clean_box);
        let n = HEIGHT * WIDTH;
        // A speck of two pixels far off, a flipped pixel and a dropped one inside.
        img.data[n + 40 * WIDTH + 5] = class::OBJECT;
        img.data[n + 40 * WIDTH + 6] = class::OBJECT;
        img.data[n + 15 * WIDTH + 30] = class::BACKGROUND;
        img.data[12 * WIDTH + 25] = 0;
        img.data[n + 12 * WIDTH + 25] = class::BACKGROUND;
        clean(&mut img);
        assert_eq!(img, clean_box);
    }
}
