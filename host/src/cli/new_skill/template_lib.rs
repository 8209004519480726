//! __NAME__: a skill for the must cell. `must new-skill` wrote this as a working start:
//! grasp a flat-lying object in the middle of the picking tote by suction and raise it a
//! hand's breadth. Change the scene sampler, the expert and the success test to your skill.
//!
//! Build with `cargo build --release`; the plugin is `target/release/lib__LIB__.so`.

use skill_api::prelude::*;

/// Height the cup starts at, above the tote floor (metres).
const START_HEIGHT: f32 = 0.30;
/// The skill is done when the object's lowest point is this high (metres).
const RAISED: f32 = 0.10;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Hover,
    Descend,
    Raise,
}

/// The skill's state within one activation.
pub struct Skill {
    phase: Phase,
    target: Pose,
}

impl Default for Skill {
    fn default() -> Self {
        Skill {
            phase: Phase::Hover,
            target: Pose::IDENTITY,
        }
    }
}

impl SkillLogic for Skill {
    fn descriptor(&self) -> Descriptor {
        Descriptor {
            name: "__NAME__",
            version: env!("CARGO_PKG_VERSION"),
            summary: "grasp a flat object by suction and raise it a hand's breadth",
            segments: &["__NAME__"],
            // ProGSS moves on from this skill once its progress reaches θ.
            threshold: 0.95,
            // The shape every head of the shipped models has: 50 actions of 7 numbers.
            head: HeadSpec {
                chunk_len: 50,
                action_dim: 7,
            },
            // `must regress` runs this many episodes and needs this share to succeed.
            regression: RegressionFloor {
                episodes: 8,
                min_success: 0.5,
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
        let mut rng = SplitMix::new(seed);
        let tote = &cell.pick_tote;
        let square = rng.index(2) as f32 * std::f32::consts::FRAC_PI_2;
        let (rot, half_height) = geom::flat_rotation(object, square + rng.range(-0.3, 0.3));
        let x = tote.center[0] + rng.range(-0.05, 0.05);
        let y = tote.center[1] + rng.range(-0.04, 0.04);
        Ok(SceneSpec {
            object_pose: Pose {
                pos: [x, y, tote.center[2] + half_height + 0.002],
                rot: rot.0,
            },
            tool_pose: Pose::at([x, y, START_HEIGHT]),
            object_in_cup: false,
            goal,
        })
    }

    fn reset(&mut self, view: &CellView) {
        self.phase = Phase::Hover;
        self.target = Pose {
            pos: geom::add(geom::top_point(&view.object), [0.0, 0.0, 0.05]),
            rot: Quat::from_yaw(geom::long_axis_yaw(&view.object)).0,
        };
    }

    fn act(&mut self, view: &CellView) -> ExpertStep {
        let tool = view.tool.pose;
        match self.phase {
            Phase::Hover if geom::reached(&tool, &self.target, 0.015, 0.12) => {
                self.phase = Phase::Descend;
                self.target.pos = geom::sub(geom::top_point(&view.object), [0.0, 0.0, 0.01]);
            }
            Phase::Descend if view.tool.attached => {
                self.phase = Phase::Raise;
                self.target.pos[2] = tool.pos[2] + RAISED + 0.03;
            }
            _ => {}
        }
        ExpertStep {
            action: Action {
                target: self.target,
                suction: if self.phase == Phase::Hover { 0 } else { 1 },
            },
            segment: 0,
        }
    }

    fn success(&self, view: &CellView) -> bool {
        view.tool.attached && geom::lowest_z(&view.object) > RAISED
    }
}

skill_api::export_skill!(Skill::default);
