//! The built-in rapier3d cell: two totes, a kinematic suction tool with speed and force
//! limits, boxes and bottles from a catalogue (`data/objects.toml`), and a top-down camera
//! over each tote that renders height and class images, exact or degraded as a real 3D
//! camera would see them; and [`perception`], what a policy cleans of those images before a
//! model reads them.
//!
//! The same scene and actions give bit-identical states ([`CELL_VERSION`] names the physics a
//! dataset was recorded with). Skills see the cell through `skill-api`'s `#[repr(C)]` view,
//! which [`Cell`] fills; nothing here knows of plugins, models or episodes.

mod camera;
mod noise;
mod objects;
pub mod perception;
mod world;

pub use self::camera::{
    CHANNELS, EYE_HEIGHT, HEIGHT, Image, MAX_HEIGHT, PIXEL, WIDTH, class, goal_image, height_value,
    neighbours4, pixel_center, render, render_reference,
};
pub use self::noise::{Camera, CameraNoise, EpisodeCameras};
pub use self::objects::{BUILTIN_OBJECTS, Catalogue, ObjectKind};
pub use self::world::{CELL_VERSION, Cell, Fault, at_workspace_edge, flat_scene, geometry};
