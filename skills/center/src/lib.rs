//! Center: bring an object that lies flat against a wall or in a corner of the picking tote
//! back to the middle of the tote, where the picking cup reaches it square from above.
//!
//! A real picking tote is rarely tidy: items slide into its walls and corners while it is
//! carried, and a suction tool that grasps them there grasps off-centre, next to a wall its
//! rod may strike. The expert grasps the object's top by suction, slides it along the floor
//! to the middle of the tote while turning it square to the walls, lets go and rises clear.
//! Success: the object rests flat within 17° of square and a few centimetres of the tote's
//! centre, released, with the cup clear above it: where pick starts from in its tasks.
//!
//! Why slide, not lift: the object never leaves the floor while center holds it, so a held,
//! lifted object always means `pick` is under way. A center that lifted the object looked,
//! at the middle of the tote, exactly like pick's first steps, and a learned progress
//! estimate could not tell one from the other (docs/experiments.md).

use skill_api::prelude::*;

/// Height of the cup above the tote floor when the skill starts and ends.
const SAFE_HEIGHT: f32 = 0.34;
/// The object counts as centred within these distances of the tote's centre (x, y).
const CENTER_TOL: [f32; 2] = [0.06, 0.045];
/// The cup is clear once this far above the object's top.
const CLEAR_ABOVE: f32 = 0.06;
/// Largest misalignment with the walls that counts as square enough (radians, about 17°):
/// what pick starts from in pick-n-pack, where flip leaves the object. Tighter (8.6°), a
/// learned center that turned an object to 10–16° counted as unfinished and was run again
/// from a state its demonstrations never show (docs/experiments.md).
const SQUARE_TOL: f32 = 0.3;
/// Largest turn away from square of a scene's object: an object slid against a wall lies
/// near square to it (radians).
const MAX_SKEW: f32 = 0.35;
const FLAT_TILT: f32 = 0.14;
const REST_SPEED: f32 = 0.05;
/// Gap the sampler leaves between the object and the wall(s) it lies against (metres).
const WALL_GAP: [f32; 2] = [0.003, 0.02];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Hover,
    Descend,
    Slide,
    Release(u32),
    Retreat,
}

/// The center skill.
pub struct Center {
    phase: Phase,
    target: Pose,
    /// Where in the centre region this episode's object goes, as fractions of the tolerance
    /// `(x, y, yaw)` in [-1, 1]. Why not the exact centre: demonstrations that all end at
    /// one point teach the progress output that only that point is done, so a learned
    /// center that ends a centimetre off reads as unfinished and ProGSS takes it up again.
    aim: [f32; 3],
}

impl Default for Center {
    fn default() -> Self {
        Center {
            phase: Phase::Hover,
            target: Pose::IDENTITY,
            aim: [0.0; 3],
        }
    }
}

/// Share of the centre tolerances the expert's aim spreads over.
const AIM_SPREAD: f32 = 0.6;

/// Three numbers in [-1, 1] fixed by the object's starting pose (so by the episode's seed).
fn aim_from(pose: &Pose) -> [f32; 3] {
    let mut rng = SplitMix::new(
        pose.pos
            .iter()
            .chain(&pose.rot)
            .fold(0xA1u64, |h, v| h.rotate_left(17) ^ v.to_bits() as u64),
    );
    [
        rng.range(-1.0, 1.0),
        rng.range(-1.0, 1.0),
        rng.range(-1.0, 1.0),
    ]
}

/// Where the object's centre may start: flat against one wall (a side) or two (a corner).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Place {
    Side(usize, f32),
    Corner(f32, f32),
}

impl SkillLogic for Center {
    fn descriptor(&self) -> Descriptor {
        Descriptor {
            name: "center",
            version: env!("CARGO_PKG_VERSION"),
            summary: "bring a flat object from a wall or corner of the picking tote to its middle",
            segments: &["center"],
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
        let mut rng = SplitMix::new(seed ^ 0xCE47);
        let tote = &cell.pick_tote;
        let quarter = (rng.range(0.0, 4.0).floor()).min(3.0) * std::f32::consts::FRAC_PI_2;
        let (rot, half_height) =
            geom::flat_rotation(object, quarter + rng.range(-MAX_SKEW, MAX_SKEW));
        let view = ObjectView {
            shape: object.shape,
            half_extents: object.half_extents,
            pose: Pose {
                pos: [0.0; 3],
                rot: rot.0,
            },
            lin_vel: [0.0; 3],
            ang_vel: [0.0; 3],
        };
        let fp = geom::footprint(&view);
        // Room for the centre along each axis, short of the walls by the footprint and a gap.
        let room = |i: usize, gap: f32| tote.inner_half[i] - fp[i] - gap;
        let sign = |r: &mut SplitMix| if r.range(0.0, 1.0) < 0.5 { -1.0 } else { 1.0 };
        // Two scenes in three against one wall, the rest in a corner.
        let place = if rng.range(0.0, 1.0) < 0.67 {
            let axis = if rng.range(0.0, 1.0) < 0.5 { 0 } else { 1 };
            Place::Side(axis, sign(&mut rng))
        } else {
            Place::Corner(sign(&mut rng), sign(&mut rng))
        };
        let mut gap = || rng.range(WALL_GAP[0], WALL_GAP[1]);
        let (x, y) = match place {
            Place::Side(axis, s) => {
                let (g_wall, g_along) = (gap(), gap());
                let along = 1 - axis;
                let at_wall = s * room(axis, g_wall);
                // Anywhere along the wall, but not at the centre line's far ends (corners).
                let span = room(along, 0.03).max(0.0);
                let t = (g_along - WALL_GAP[0]) / (WALL_GAP[1] - WALL_GAP[0]) * 2.0 - 1.0;
                let off = t * span;
                if axis == 0 {
                    (at_wall, off)
                } else {
                    (off, at_wall)
                }
            }
            Place::Corner(sx, sy) => (sx * room(0, gap()), sy * room(1, gap())),
        };
        if room(0, 0.0) <= 0.0 || room(1, 0.0) <= 0.0 {
            return Err(format!("{} does not fit in the picking tote", object.name));
        }
        Ok(SceneSpec {
            object_pose: Pose {
                pos: [
                    tote.center[0] + x,
                    tote.center[1] + y,
                    tote.center[2] + half_height + 0.002,
                ],
                rot: rot.0,
            },
            tool_pose: Pose::at([tote.center[0], tote.center[1], SAFE_HEIGHT]),
            object_in_cup: false,
            goal,
        })
    }

    fn reset(&mut self, view: &CellView) {
        let obj = &view.object;
        self.phase = Phase::Hover;
        self.aim = aim_from(&obj.pose);
        self.target = Pose {
            pos: geom::add(geom::top_point(obj), [0.0, 0.0, 0.06]),
            rot: Quat::from_yaw(geom::long_axis_yaw(obj)).0,
        };
    }

    fn act(&mut self, view: &CellView) -> ExpertStep {
        let tool = view.tool.pose;
        let obj = &view.object;
        let reached = geom::reached(&tool, &self.target, 0.004, 0.03);
        let near = geom::reached(&tool, &self.target, 0.015, 0.12);
        match self.phase {
            Phase::Hover if near => {
                self.phase = Phase::Descend;
                self.target.pos = geom::sub(geom::top_point(obj), [0.0, 0.0, 0.01]);
            }
            Phase::Hover => {
                self.target.pos = geom::add(geom::top_point(obj), [0.0, 0.0, 0.06]);
            }
            Phase::Descend if view.tool.attached => {
                // Turn the object square on the way; the tool holds it off its centre by
                // `off`, which turns with it, and the object's centre goes to the aim.
                let tote = view.geometry.pick_tote.center;
                let [ax, ay, ayaw] = self.aim.map(|a| a * AIM_SPREAD);
                let yaw = geom::yaw_to_square(geom::long_axis_yaw(obj)) + ayaw * SQUARE_TOL;
                let turn = Quat::from_yaw(yaw);
                let off = turn.rotate(geom::sub(tool.pos, obj.pose.pos));
                let goal = [
                    tote[0] + ax * CENTER_TOL[0] + off[0],
                    tote[1] + ay * CENTER_TOL[1] + off[1],
                ];
                self.phase = Phase::Slide;
                self.target = Pose {
                    pos: [goal[0], goal[1], tool.pos[2]],
                    rot: (turn * Quat(tool.rot)).normalized().0,
                };
            }
            Phase::Slide if reached => self.phase = Phase::Release(0),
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
            segment: 0,
        }
    }

    fn success(&self, view: &CellView) -> bool {
        let obj = &view.object;
        let c = view.geometry.pick_tote.center;
        let centred = (obj.pose.pos[0] - c[0]).abs() < CENTER_TOL[0]
            && (obj.pose.pos[1] - c[1]).abs() < CENTER_TOL[1];
        !view.tool.attached
            && !view.tool.in_contact
            && centred
            && geom::speed(obj) < REST_SPEED
            && geom::rest(obj).tilt < FLAT_TILT
            && geom::yaw_to_square(geom::long_axis_yaw(obj)).abs() < SQUARE_TOL
            && view.tool.pose.pos[2] > geom::top_point(obj)[2] + CLEAR_ABOVE
    }
}

skill_api::export_skill!(Center::default);

#[cfg(test)]
mod tests {
    use super::*;

    fn long_box() -> ObjectSpec {
        ObjectSpec {
            name: "long-box".into(),
            shape: ObjectShape::Cuboid,
            half_extents: [0.035, 0.12, 0.03],
            mass: 0.25,
            friction: 0.8,
        }
    }

    #[test]
    fn scenes_lie_against_a_wall_and_inside_the_tote() {
        let tote = ToteView {
            center: [-0.32, 0.0, 0.0],
            inner_half: [0.25, 0.20],
            wall_height: 0.18,
            wall_thickness: 0.02,
        };
        let cell = CellGeometry {
            pick_tote: tote,
            pack_tote: tote,
            limits: ToolLimits {
                max_lin_speed: 0.4,
                max_ang_speed: 2.0,
            },
            dt: 1.0 / 60.0,
        };
        let skill = Center::default();
        for seed in 0..200 {
            let s = skill
                .sample_scene(seed, &long_box(), &cell, Corner::TopLeft)
                .unwrap();
            let view = ObjectView {
                shape: ObjectShape::Cuboid,
                half_extents: long_box().half_extents,
                pose: s.object_pose,
                lin_vel: [0.0; 3],
                ang_vel: [0.0; 3],
            };
            let fp = geom::footprint(&view);
            let gaps: Vec<f32> = (0..2)
                .map(|i| tote.inner_half[i] - fp[i] - (s.object_pose.pos[i] - tote.center[i]).abs())
                .collect();
            assert!(
                gaps.iter().all(|&g| g > 0.0),
                "seed {seed}: inside, {gaps:?}"
            );
            assert!(
                gaps.iter().any(|&g| g <= WALL_GAP[1] + 1e-4),
                "seed {seed}: against a wall, {gaps:?}"
            );
        }
    }
}
