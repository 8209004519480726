//! Push: fit an object lying in the packing tote tightly into the goal corner.
//!
//! Two segments. *Orientation*: the cup presses on the object's top and holds it by suction,
//! draws it where it can turn freely and turns it square to the walls. *Position*: slides it
//! along the floor toward a point past both corner walls; the cell's tool stops where the
//! held object meets them, and the cup lets go once it rests there. Success: square within
//! 5° and each side within 2 cm of its corner wall, released.
//!
//! The turn is never skipped, however small: a learned policy cannot see a threshold on 2°
//! of yaw through 9 mm pixels, and an expert that switches strategy at one teaches it an
//! average of both (a trial that slid nearly square objects straight in did exactly that).

use skill_api::prelude::*;

const SAFE_HEIGHT: f32 = 0.34;
/// Largest misalignment with the walls that counts as square (radians, 5°).
const SQUARE_TOL: f32 = 0.087;
/// Largest gap between a side and its corner wall (metres).
const CORNER_GAP: f32 = 0.02;
/// Gap the expert aims for: past the wall. The cell's tool yields where the held object
/// meets a wall, so the slide stops there; a learned slide that falls a few centimetres
/// short of this aim still ends at the wall, inside the tolerance.
const AIM_GAP: f32 = -0.015;
/// Gap at which a side counts as at its wall (the slide is over when both are).
/// (The cell's tool stops the held object 2 mm short of a wall.)
const AT_WALL: f32 = 0.004;
const FLAT_TILT: f32 = 0.14;
const REST_SPEED: f32 = 0.05;

pub const ORIENTATION: u32 = 0;
pub const POSITION: u32 = 1;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Hover,
    Press,
    Clear,
    Turn,
    Slide,
    Release(u32),
    Retreat,
}

/// The push skill.
pub struct Push {
    phase: Phase,
    target: Pose,
}

impl Default for Push {
    fn default() -> Self {
        Push {
            phase: Phase::Hover,
            target: Pose::IDENTITY,
        }
    }
}

fn is_square(obj: &ObjectView) -> bool {
    geom::yaw_to_square(geom::long_axis_yaw(obj)).abs() < SQUARE_TOL
        && geom::rest(obj).tilt < FLAT_TILT
}

/// Half extents along world x and y of all the floor the object covers while it is turned
/// about its centre from its yaw to square (the footprint at 9 yaws on the way).
///
/// Why not the footprint's whole radius: that drew the object about 10 cm clear of the walls
/// even for a 2° turn, so from a nearly square object near its corner (a nudge's redo) the
/// expert went away from the corner before its turn and toward it after, from nearly the
/// same frames, and a learned push took the median and stalled against one wall.
fn swept_footprint(obj: &ObjectView) -> [f32; 2] {
    let turn = geom::yaw_to_square(geom::long_axis_yaw(obj));
    (0..=8).fold([0.0f32; 2], |acc, k| {
        let turned = ObjectView {
            pose: Pose {
                rot: (Quat::from_yaw(turn * k as f32 / 8.0) * Quat(obj.pose.rot))
                    .normalized()
                    .0,
                ..obj.pose
            },
            ..*obj
        };
        let [ex, ey] = geom::footprint(&turned);
        [acc[0].max(ex), acc[1].max(ey)]
    })
}

impl Push {
    fn segment(&self) -> u32 {
        match self.phase {
            Phase::Hover | Phase::Press | Phase::Clear | Phase::Turn => ORIENTATION,
            _ => POSITION,
        }
    }

    /// `from` moved so that the held object ends `AIM_GAP` from both corner walls.
    fn slide_target(view: &CellView, from: &Pose) -> Pose {
        let gaps = geom::corner_gaps(view);
        let (sx, sy) = view.goal.signs();
        Push::shift(from, [sx * (gaps[0] - AIM_GAP), sy * (gaps[1] - AIM_GAP)])
    }

    fn shift(tool: &Pose, by: [f32; 2]) -> Pose {
        Pose {
            pos: [tool.pos[0] + by[0], tool.pos[1] + by[1], tool.pos[2]],
            rot: tool.rot,
        }
    }
}

impl SkillLogic for Push {
    fn descriptor(&self) -> Descriptor {
        Descriptor {
            name: "push",
            version: env!("CARGO_PKG_VERSION"),
            summary: "turn an object square to the walls, then slide it into the goal corner",
            segments: &["orientation", "position"],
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
            step_limit: 900,
        }
    }

    fn sample_scene(
        &self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> Result<SceneSpec, String> {
        let mut rng = SplitMix::new(seed ^ 0x9054);
        let tote = &cell.pack_tote;
        let square = (rng.index(2) as f32) * std::f32::consts::FRAC_PI_2;
        // Where push starts in its tasks: as pack leaves the object, within 17° of square,
        // the cup a few centimetres above it (pack's success holds as soon as it has let go
        // and risen clear) and turned as it carried it.
        let (rot, half_height) = geom::flat_rotation(object, square + rng.range(-0.3, 0.3));
        let [qx, qy] = tote.quarter_center(goal);
        let probe = ObjectView {
            shape: object.shape,
            half_extents: object.half_extents,
            pose: Pose {
                pos: [qx, qy, half_height],
                rot: rot.0,
            },
            lin_vel: [0.0; 3],
            ang_vel: [0.0; 3],
        };
        let [ex, ey] = geom::footprint(&probe);
        let fit = |c: f32, q: f32, half: f32, e: f32, jitter: f32| {
            let room = (half - e - 0.008).max(0.0);
            (q + jitter).clamp(c - room, c + room)
        };
        let x = fit(
            tote.center[0],
            qx,
            tote.inner_half[0],
            ex,
            rng.range(-0.03, 0.03),
        );
        let y = fit(
            tote.center[1],
            qy,
            tote.inner_half[1],
            ey,
            rng.range(-0.02, 0.02),
        );
        let placed = ObjectView {
            pose: Pose {
                pos: [x, y, half_height],
                rot: rot.0,
            },
            ..probe
        };
        Ok(SceneSpec {
            object_pose: Pose {
                pos: [x, y, tote.center[2] + half_height + 0.002],
                rot: rot.0,
            },
            tool_pose: Pose {
                pos: [x, y, 2.0 * half_height + rng.range(0.05, 0.08)],
                rot: Quat::from_yaw(geom::long_axis_yaw(&placed)).0,
            },
            object_in_cup: false,
            goal,
        })
    }

    fn reset(&mut self, view: &CellView) {
        let obj = &view.object;
        self.phase = Phase::Hover;
        self.target = Pose {
            pos: geom::add(geom::top_point(obj), [0.0, 0.0, 0.05]),
            rot: Quat::from_yaw(geom::long_axis_yaw(obj)).0,
        };
    }

    fn act(&mut self, view: &CellView) -> ExpertStep {
        let tool = view.tool.pose;
        let obj = &view.object;
        let tote = &view.geometry.pack_tote;
        let reached = geom::reached(&tool, &self.target, 0.004, 0.02);
        // Hovering and drawing the object clear need no precision; turning and sliding do.
        let near = geom::reached(&tool, &self.target, 0.012, 0.12);
        match self.phase {
            Phase::Hover if near => {
                self.phase = Phase::Press;
                self.target.pos = geom::sub(geom::top_point(obj), [0.0, 0.0, 0.01]);
            }
            Phase::Press if view.tool.attached => {
                // Where the object can turn without touching a wall.
                self.phase = Phase::Clear;
                let swept = swept_footprint(obj);
                let room = |i: usize| (tote.inner_half[i] - swept[i] - 0.012).max(0.0);
                let c = tote.center;
                let p = obj.pose.pos;
                let free = [
                    p[0].clamp(c[0] - room(0), c[0] + room(0)),
                    p[1].clamp(c[1] - room(1), c[1] + room(1)),
                ];
                self.target = Push::shift(&tool, [free[0] - p[0], free[1] - p[1]]);
                self.target.pos[2] = tool.pos[2];
            }
            Phase::Clear if near => {
                self.phase = Phase::Turn;
                let turn = geom::yaw_to_square(geom::long_axis_yaw(obj));
                self.target.rot = (Quat::from_yaw(turn) * Quat(tool.rot)).normalized().0;
            }
            Phase::Turn if reached => {
                self.phase = Phase::Slide;
                self.target = Push::slide_target(view, &self.target);
            }
            // At both walls the tool yields and never reaches the target; let go once the
            // object has stopped there (a bottle let go while still moving rolls away).
            Phase::Slide
                if reached
                    || (geom::corner_gaps(view).iter().all(|&g| g < AT_WALL)
                        && geom::speed(obj) < REST_SPEED * 0.2) =>
            {
                // Let go where the tool is: the target past the wall, once nothing holds the
                // tool back, would drive the cup into the object.
                self.phase = Phase::Release(0);
                self.target.pos = tool.pos;
            }
            Phase::Release(n) if n >= 12 => {
                self.phase = Phase::Retreat;
                self.target.pos[2] = SAFE_HEIGHT;
            }
            Phase::Release(n) => self.phase = Phase::Release(n + 1),
            _ => {}
        }
        let suction = match self.phase {
            Phase::Hover => 0,
            Phase::Release(_) | Phase::Retreat => -1,
            _ => 1,
        };
        ExpertStep {
            action: Action {
                target: self.target,
                suction,
            },
            segment: self.segment(),
        }
    }

    fn success(&self, view: &CellView) -> bool {
        let [gx, gy] = geom::corner_gaps(view);
        !view.tool.attached
            && !view.tool.in_contact
            && geom::speed(&view.object) < REST_SPEED
            && is_square(&view.object)
            && (-0.005..=CORNER_GAP).contains(&gx)
            && (-0.005..=CORNER_GAP).contains(&gy)
    }

    fn segment_success(&self, view: &CellView, segment: u32) -> bool {
        match segment {
            ORIENTATION => is_square(&view.object),
            _ => self.success(view),
        }
    }
}

skill_api::export_skill!(Push::default);
