//! Pick: grasp a flat-lying object in the picking tote by suction and lift it clear.
//!
//! The expert hovers over the object's top, descends with suction on until the cup holds
//! it, and lifts straight up above the tote walls.

use skill_api::prelude::*;

/// Height of the cup when carrying an object.
const CARRY_HEIGHT: f32 = 0.34;
/// How far above the object's top the cup is when pick starts in a task: flip's and
/// center's success hold as soon as the cup has risen clear, and pick takes over there.
const START_ABOVE: [f32; 2] = [0.04, 0.07];
/// The object counts as lifted when its lowest point clears the walls by this much.
const CLEARANCE: f32 = 0.03;
/// Cosine of the largest tilt (about 17°) from vertical of a standing object's long axis.
const STANDING_COS: f32 = 0.956;
/// Room above `CLEARANCE` that the lift leaves under an object hanging deep below the cup.
const HANG_ROOM: f32 = 0.03;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Hover,
    Descend,
    Lift,
}

/// The pick skill.
pub struct Pick {
    phase: Phase,
    target: Pose,
}

impl Default for Pick {
    fn default() -> Self {
        Pick {
            phase: Phase::Hover,
            target: Pose::IDENTITY,
        }
    }
}

/// Whether the object stands on its end: its long axis (a bottle's axis) within about 17°
/// of vertical.
fn standing(obj: &ObjectView) -> bool {
    let long = match obj.shape {
        ObjectShape::Cylinder => 2,
        ObjectShape::Cuboid => geom::long_axis_index(obj.half_extents),
    };
    geom::axis(Quat(obj.pose.rot), long)[2].abs() > STANDING_COS
}

/// The cup rotation for grasping from above: facing down, turned with the long axis.
fn grasp_rotation(obj: &ObjectView) -> Quat {
    Quat::from_yaw(geom::long_axis_yaw(obj))
}

impl SkillLogic for Pick {
    fn descriptor(&self) -> Descriptor {
        Descriptor {
            name: "pick",
            version: env!("CARGO_PKG_VERSION"),
            summary: "grasp a flat-lying (or standing) object by suction and lift it out of reach of the walls",
            segments: &["pick"],
            threshold: 0.97,
            head: HeadSpec {
                chunk_len: 50,
                action_dim: 7,
            },
            // Set from `must regress --model models/default --episodes 40` (README,
            // "Results"), with room for 8-episode noise.
            regression: RegressionFloor {
                episodes: 8,
                min_success: 0.75,
            },
            step_limit: 600,
        }
    }

    fn sample_scene(
        &self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> Result<SceneSpec, String> {
        // Where pick starts in its tasks: the object flat and near square to the walls (as
        // flip and center leave it, within 17°), the cup just above it. A learned pick is
        // only ever trained from there, so its regression suite starts there too.
        let mut rng = SplitMix::new(seed ^ 0x91C4);
        let tote = &cell.pick_tote;
        let square = rng.index(2) as f32 * std::f32::consts::FRAC_PI_2;
        let (rot, half_height) = geom::flat_rotation(object, square + rng.range(-0.3, 0.3));
        let x = tote.center[0] + rng.range(-0.08, 0.08);
        let y = tote.center[1] + rng.range(-0.05, 0.05);
        Ok(SceneSpec {
            object_pose: Pose {
                pos: [x, y, tote.center[2] + half_height + 0.002],
                rot: rot.0,
            },
            tool_pose: Pose::at([
                x,
                y,
                tote.center[2] + 2.0 * half_height + rng.range(START_ABOVE[0], START_ABOVE[1]),
            ]),
            object_in_cup: false,
            goal,
        })
    }

    fn reset(&mut self, view: &CellView) {
        let obj = &view.object;
        self.phase = Phase::Hover;
        self.target = Pose {
            pos: geom::add(geom::top_point(obj), [0.0, 0.0, 0.06]),
            rot: grasp_rotation(obj).0,
        };
    }

    fn act(&mut self, view: &CellView) -> ExpertStep {
        let tool = view.tool.pose;
        let obj = &view.object;
        match self.phase {
            // Hovering needs no precision: descend before a full stop.
            Phase::Hover if geom::reached(&tool, &self.target, 0.015, 0.12) => {
                self.phase = Phase::Descend;
                self.target.pos = geom::sub(geom::top_point(obj), [0.0, 0.0, 0.01]);
            }
            Phase::Hover => {
                // Follow the object if it still moves.
                self.target.pos = geom::add(geom::top_point(obj), [0.0, 0.0, 0.06]);
            }
            Phase::Descend if view.tool.attached => {
                self.phase = Phase::Lift;
                // The carry height; for an object picked standing on its end (by its end
                // face: it hangs deep under the cup) as high as its lowest point needs to
                // clear the walls with room to spare. Only then: every other start lifts
                // exactly as 0.3.0 did, so heads trained on 0.3.0 still fit (0.3.1).
                let walls = view.geometry.pick_tote.center[2] + view.geometry.pick_tote.wall_height;
                let hang = tool.pos[2] - geom::lowest_z(obj);
                let z = if standing(obj) {
                    CARRY_HEIGHT.max(walls + CLEARANCE + HANG_ROOM + hang)
                } else {
                    CARRY_HEIGHT
                };
                self.target = Pose {
                    pos: [tool.pos[0], tool.pos[1], z],
                    rot: tool.rot,
                };
            }
            _ => {}
        }
        let suction = if self.phase == Phase::Hover { 0 } else { 1 };
        ExpertStep {
            action: Action {
                target: self.target,
                suction,
            },
            segment: 0,
        }
    }

    fn success(&self, view: &CellView) -> bool {
        let walls = view.geometry.pick_tote.center[2] + view.geometry.pick_tote.wall_height;
        view.tool.attached && geom::lowest_z(&view.object) > walls + CLEARANCE
    }
}

skill_api::export_skill!(Pick::default);
