//! The built-in rapier3d cell: totes, suction tool, objects and cameras.

mod camera;
mod noise;
mod objects;
mod world;

pub use self::camera::{
    CHANNELS, EYE_HEIGHT, HEIGHT, Image, MAX_HEIGHT, PIXEL, WIDTH, class, goal_image, height_value,
    neighbours4, pixel_center, render, render_reference,
};
pub use self::noise::{Camera, CameraNoise, EpisodeCameras};
pub use self::objects::{BUILTIN_OBJECTS, Catalogue, ObjectKind};
pub use self::world::{CELL_VERSION, Cell, Fault, flat_scene, geometry};
