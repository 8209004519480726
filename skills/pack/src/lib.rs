//! Pack: carry a held object over the packing tote and set it down in the goal quarter.
//!
//! The expert carries the object at a safe height to above the centre of the goal corner's
//! quarter, lowers it until it nearly touches the floor, lets go and backs up.

use skill_api::prelude::*;

const CARRY_HEIGHT: f32 = 0.34;
const REST_SPEED: f32 = 0.05;
const FLAT_TILT: f32 = 0.14;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Carry,
    Lower,
    Release(u32),
    Retreat,
}

/// The pack skill.
pub struct Pack {
    phase: Phase,
    target: Pose,
}

impl Default for Pack {
    fn default() -> Self {
        Pack {
            phase: Phase::Carry,
            target: Pose::IDENTITY,
        }
    }
}

impl SkillLogic for Pack {
    fn descriptor(&self) -> Descriptor {
        Descriptor {
            name: "pack",
            version: env!("CARGO_PKG_VERSION"),
            summary: "set a held object down in the goal quarter of the packing tote",
            segments: &["pack"],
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
            step_limit: 700,
        }
    }

    fn sample_scene(
        &self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> Result<SceneSpec, String> {
        let mut rng = SplitMix::new(seed ^ 0x9ACC);
        let tote = &cell.pick_tote;
        // As pick hands it over in its tasks: within 17° of square to the walls.
        let square = rng.index(2) as f32 * std::f32::consts::FRAC_PI_2;
        let (rot, half_height) = geom::flat_rotation(object, square + rng.range(-0.3, 0.3));
        let x = tote.center[0] + rng.range(-0.08, 0.08);
        let y = tote.center[1] + rng.range(-0.06, 0.06);
        let tool = [x, y, CARRY_HEIGHT];
        Ok(SceneSpec {
            object_pose: Pose {
                pos: [x, y, CARRY_HEIGHT - half_height],
                rot: rot.0,
            },
            tool_pose: Pose {
                pos: tool,
                rot: Quat::from_yaw(Quat(rot.0).yaw()).0,
            },
            object_in_cup: true,
            goal,
        })
    }

    fn reset(&mut self, view: &CellView) {
        // The quarter's centre, moved in where the object as held would touch a wall.
        let tote = &view.geometry.pack_tote;
        let [qx, qy] = tote.quarter_center(view.goal);
        let fp = geom::footprint(&view.object);
        let fit = |i: usize, q: f32| {
            let room = (tote.inner_half[i] - fp[i] - 0.01).max(0.0);
            q.clamp(tote.center[i] - room, tote.center[i] + room)
        };
        // The tool holds the object off-centre by this much.
        let off = geom::sub(view.tool.pose.pos, view.object.pose.pos);
        let (x, y) = (fit(0, qx) + off[0], fit(1, qy) + off[1]);
        let tool = view.tool.pose;
        self.phase = Phase::Carry;
        self.target = Pose {
            pos: [x, y, CARRY_HEIGHT.max(tool.pos[2])],
            rot: tool.rot,
        };
    }

    fn act(&mut self, view: &CellView) -> ExpertStep {
        let tool = view.tool.pose;
        let reached = geom::reached(&tool, &self.target, 0.004, 0.03);
        // The carry waypoint needs no precision; lowering does.
        let near = geom::reached(&tool, &self.target, 0.015, 0.12);
        match self.phase {
            Phase::Carry if near => {
                self.phase = Phase::Lower;
                let floor = view.geometry.pack_tote.center[2];
                let drop = geom::lowest_z(&view.object) - floor - 0.006;
                self.target.pos[2] -= drop.max(0.0);
            }
            Phase::Lower if reached => self.phase = Phase::Release(0),
            Phase::Release(n) if n >= 12 => {
                self.phase = Phase::Retreat;
                self.target.pos[2] = CARRY_HEIGHT;
            }
            Phase::Release(n) => self.phase = Phase::Release(n + 1),
            _ => {}
        }
        let suction = match self.phase {
            Phase::Release(_) | Phase::Retreat => -1,
            _ => 0,
        };
        ExpertStep {
            action: Action {
                target: self.target,
                suction,
            },
            segment: 0,
        }
    }

    fn success(&self, view: &CellView) -> bool {
        let obj = &view.object;
        !view.tool.attached
            && !view.tool.in_contact
            && geom::speed(obj) < REST_SPEED
            && geom::rest(obj).tilt < FLAT_TILT
            && view.geometry.pack_tote.in_quarter(view.goal, obj.pose.pos)
    }
}

skill_api::export_skill!(Pack::default);
