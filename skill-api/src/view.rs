//! The plain `#[repr(C)]` data that crosses the plugin boundary: a read-only view of the
//! cell, the scene a sampler proposes, and the action an expert takes.
//!
//! Frame: metres, radians, `z` up. The picking tote is at `-x`, the packing tote at `+x`.
//! In a tote's top-down camera image, up is `+y` and right is `+x`, which is what the goal
//! corners name: top-left is the `(-x, +y)` corner of the packing tote.
//!
//! The tool pose is the pose of the suction cup's tip. With the identity rotation the cup
//! faces straight down (`-z`); the tool's rod runs along its local `+z`.

use abi_stable::StableAbi;
use abi_stable::std_types::RString;

/// A rigid pose: position and unit quaternion `[x, y, z, w]`.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub pos: [f32; 3],
    pub rot: [f32; 4],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        pos: [0.0; 3],
        rot: [0.0, 0.0, 0.0, 1.0],
    };

    pub fn at(pos: [f32; 3]) -> Pose {
        Pose {
            pos,
            rot: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

impl Default for Pose {
    fn default() -> Self {
        Pose::IDENTITY
    }
}

/// Geometry of one tote. `center` is the centre of the inner floor surface.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct ToteView {
    pub center: [f32; 3],
    /// Half the inner size along x and y.
    pub inner_half: [f32; 2],
    pub wall_height: f32,
    pub wall_thickness: f32,
}

impl ToteView {
    /// Inner corner `(x, y)` of the floor for a goal corner.
    pub fn corner(&self, corner: Corner) -> [f32; 2] {
        let (sx, sy) = corner.signs();
        [
            self.center[0] + sx * self.inner_half[0],
            self.center[1] + sy * self.inner_half[1],
        ]
    }

    /// Centre `(x, y)` of the quarter of the floor at a corner.
    pub fn quarter_center(&self, corner: Corner) -> [f32; 2] {
        let (sx, sy) = corner.signs();
        [
            self.center[0] + sx * self.inner_half[0] * 0.5,
            self.center[1] + sy * self.inner_half[1] * 0.5,
        ]
    }

    /// Whether `(x, y)` lies inside the quarter of the floor at a corner.
    pub fn in_quarter(&self, corner: Corner, p: [f32; 3]) -> bool {
        let (sx, sy) = corner.signs();
        self.contains_xy(p, 0.0)
            && (p[0] - self.center[0]) * sx > 0.0
            && (p[1] - self.center[1]) * sy > 0.0
    }

    /// Whether `(x, y)` lies inside the tote's inner floor, shrunk by `margin`.
    pub fn contains_xy(&self, p: [f32; 3], margin: f32) -> bool {
        (p[0] - self.center[0]).abs() <= self.inner_half[0] - margin
            && (p[1] - self.center[1]).abs() <= self.inner_half[1] - margin
    }
}

/// Per-step speed limits of the kinematic tool.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct ToolLimits {
    /// Metres per second.
    pub max_lin_speed: f32,
    /// Radians per second.
    pub max_ang_speed: f32,
}

/// The fixed part of the cell.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct CellGeometry {
    pub pick_tote: ToteView,
    pub pack_tote: ToteView,
    pub limits: ToolLimits,
    /// Seconds per control step.
    pub dt: f32,
}

/// The collision shape of an object.
#[repr(u8)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectShape {
    /// A box; `half_extents` are its half sizes along local x, y, z.
    Cuboid,
    /// A cylinder along local z; `half_extents` are `[radius, radius, half_height]`.
    Cylinder,
}

/// An object as the data file describes it.
#[repr(C)]
#[derive(StableAbi, Clone, Debug, PartialEq)]
pub struct ObjectSpec {
    pub name: RString,
    pub shape: ObjectShape,
    pub half_extents: [f32; 3],
    pub mass: f32,
    pub friction: f32,
}

/// The object as it is now.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct ObjectView {
    pub shape: ObjectShape,
    pub half_extents: [f32; 3],
    pub pose: Pose,
    pub lin_vel: [f32; 3],
    pub ang_vel: [f32; 3],
}

/// The suction tool as it is now.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct ToolView {
    pub pose: Pose,
    /// Suction is switched on.
    pub suction_on: bool,
    /// The object is held by the cup.
    pub attached: bool,
    /// The tool touches the object this step (always true while attached).
    pub in_contact: bool,
    /// Radius of the suction cup.
    pub cup_radius: f32,
}

/// A goal corner of the packing tote, as seen in its top-down camera image.
#[repr(u8)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Corner {
    TopLeft,
    TopRight,
    BottomLeft,
    BottomRight,
}

impl Corner {
    pub const ALL: [Corner; 4] = [
        Corner::TopLeft,
        Corner::TopRight,
        Corner::BottomLeft,
        Corner::BottomRight,
    ];

    /// Signs of the corner's direction from the tote centre, `(x, y)`.
    pub fn signs(self) -> (f32, f32) {
        match self {
            Corner::TopLeft => (-1.0, 1.0),
            Corner::TopRight => (1.0, 1.0),
            Corner::BottomLeft => (-1.0, -1.0),
            Corner::BottomRight => (1.0, -1.0),
        }
    }

    /// The name used in task files, reports and instructions, e.g. `top-left`.
    pub fn name(self) -> &'static str {
        match self {
            Corner::TopLeft => "top-left",
            Corner::TopRight => "top-right",
            Corner::BottomLeft => "bottom-left",
            Corner::BottomRight => "bottom-right",
        }
    }

    pub fn from_name(name: &str) -> Option<Corner> {
        Corner::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// A read-only view of the whole cell, handed to experts and success tests.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct CellView {
    /// Control steps since the episode began.
    pub step: u64,
    pub geometry: CellGeometry,
    pub tool: ToolView,
    pub object: ObjectView,
    pub goal: Corner,
}

/// An initial state proposed by a skill's scene sampler.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct SceneSpec {
    pub object_pose: Pose,
    pub tool_pose: Pose,
    /// The object starts held by the cup (the cell attaches it at `object_pose`).
    pub object_in_cup: bool,
    pub goal: Corner,
}

/// One control action: a target pose for the tool and a suction command.
///
/// The cell moves the tool toward `target` under its speed limits, so a far target is
/// approached over several steps, never jumped to. `suction` is `1` on, `-1` off, `0` hold.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct Action {
    pub target: Pose,
    pub suction: i8,
}

/// What an expert does this step.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct ExpertStep {
    pub action: Action,
    /// Index of the segment the expert is in.
    pub segment: u32,
}
