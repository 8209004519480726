//! Flip: bring an object that leans against a picking-tote wall, or stands on its end in
//! either tote, down so it lies flat and can be picked (or lies packed).
//!
//! The expert grasps the upward (for a standing object: a side) face by suction, lifts the
//! object clear of the floor, backs away from the nearest wall of the tote it is in, turns
//! it flat about the cup, lowers it onto the floor and lets go.

use skill_api::prelude::*;

/// Lean angle from the floor, sampled uniformly in this range (radians).
const LEAN_MIN: f32 = 0.70;
const LEAN_MAX: f32 = 0.95;
/// Largest turn about the vertical away from square to the wall (radians).
const MAX_SKEW: f32 = 0.3;
/// Lying flat means tilted less than this (radians).
const FLAT_TILT: f32 = 0.14;
/// Lying down (not standing on an end) means the long axis within this of level: the sine
/// of about 17°. `rest().tilt` alone counts an object standing on its end as flat.
const LEVEL_SIN: f32 = 0.29;
/// Standing on its end means the long axis within about 17° of vertical (its cosine).
const STANDING_COS: f32 = 0.956;
/// Room a box laid down from standing keeps from the walls (metres).
const WALL_ROOM: f32 = 0.02;
/// At rest means slower than this (m/s).
const REST_SPEED: f32 = 0.05;
const SAFE_HEIGHT: f32 = 0.32;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Approach,
    Grasp,
    Lift,
    BackOff,
    Turn,
    Lower,
    Release(u32),
    Retreat,
}

/// The flip skill.
pub struct Flip {
    phase: Phase,
    /// Pose the current phase drives the tool to.
    target: Pose,
}

impl Default for Flip {
    fn default() -> Self {
        Flip {
            phase: Phase::Approach,
            target: Pose::IDENTITY,
        }
    }
}

/// Index of the object's thinnest axis.
fn thin_axis(h: Vec3) -> usize {
    (0..3).min_by(|&a, &b| h[a].total_cmp(&h[b])).unwrap_or(2)
}

/// The pose of an object leaning at `lean` (from the floor) against the wall of `tote` whose
/// inward normal is `n`, `along` metres along that wall from its middle.
/// `skew` turns the object about the vertical so that it leans on one corner.
pub fn leaning_pose(
    obj: &ObjectSpec,
    tote: &ToteView,
    n: Vec3,
    lean: f32,
    skew: f32,
    along: f32,
) -> Pose {
    let h = obj.half_extents;
    let (long, thin) = match obj.shape {
        ObjectShape::Cylinder => (2, 0),
        ObjectShape::Cuboid => (geom::long_axis_index(h), thin_axis(h)),
    };
    let third = 3 - long - thin;
    let up = [0.0, 0.0, 1.0];
    let u = geom::add(geom::scale(n, -lean.cos()), geom::scale(up, lean.sin()));
    let v = geom::add(geom::scale(n, lean.sin()), geom::scale(up, lean.cos()));
    let w = geom::cross(u, v);
    let mut cols = [[0.0; 3]; 3];
    cols[long] = u;
    cols[thin] = v;
    cols[third] = w;
    // Keep the frame right-handed whatever the axis order.
    if geom::dot(geom::cross(cols[0], cols[1]), cols[2]) < 0.0 {
        cols[third] = geom::scale(w, -1.0);
    }
    let rot = Quat::from_yaw(skew) * Quat::from_axes(cols[0], cols[1], cols[2]);
    let mut lowest = f32::MAX;
    let mut toward_wall = f32::MIN;
    for corner in 0..8 {
        let c: Vec3 = std::array::from_fn(|i| if corner >> i & 1 == 1 { h[i] } else { -h[i] });
        let p = rot.rotate(c);
        lowest = lowest.min(p[2]);
        toward_wall = toward_wall.max(-geom::dot(p, n));
    }
    let wall_dist = if n[0].abs() > 0.5 {
        tote.inner_half[0]
    } else {
        tote.inner_half[1]
    };
    let along_dir = [-n[1], n[0], 0.0];
    let center = geom::add(
        geom::add(
            tote.center,
            geom::scale(n, -(wall_dist - 0.002 - toward_wall)),
        ),
        geom::scale(along_dir, along),
    );
    Pose {
        pos: [center[0], center[1], tote.center[2] - lowest + 0.002],
        rot: rot.0,
    }
}

/// The face a cup grasps on a leaning object: its point and outward normal. For a box, the
/// broad face that looks up and away from the wall (its thinnest axis); for a bottle, the
/// side that looks most nearly up. On a box standing on its end, the broad face that looks
/// toward the middle of its tote: the box then lies down along that face's normal, where
/// the tote has the most room.
fn grasp_face(view: &CellView) -> (Vec3, Vec3) {
    let obj = &view.object;
    let rot = Quat(obj.pose.rot);
    let h = obj.half_extents;
    let (normal, depth) = match obj.shape {
        ObjectShape::Cylinder => {
            let a = geom::axis(rot, 2);
            (
                geom::normalize(geom::sub([0.0, 0.0, 1.0], geom::scale(a, a[2]))),
                h[0],
            )
        }
        ObjectShape::Cuboid if standing(obj) => {
            let i = thin_axis(h);
            let n = geom::axis(rot, i);
            let inward = geom::sub(tote_of(view).center, obj.pose.pos);
            (
                if geom::dot(n, inward) < 0.0 {
                    geom::scale(n, -1.0)
                } else {
                    n
                },
                h[i],
            )
        }
        ObjectShape::Cuboid => {
            let i = thin_axis(h);
            let n = geom::axis(rot, i);
            (if n[2] < 0.0 { geom::scale(n, -1.0) } else { n }, h[i])
        }
    };
    (geom::add(obj.pose.pos, geom::scale(normal, depth)), normal)
}

/// Whether a box stands on its end: its long axis within about 17° of vertical. (A bottle
/// standing upright is already at rest as the paper's flip leaves it.)
fn standing(obj: &ObjectView) -> bool {
    obj.shape == ObjectShape::Cuboid
        && geom::axis(Quat(obj.pose.rot), geom::long_axis_index(obj.half_extents))[2].abs()
            > STANDING_COS
}

/// Where the cup takes a standing box before turning it down: as it is, moved in from the
/// walls until the box, lying along the grasped face's normal `n` under the cup, clears
/// them. (A leaning box backs away from its wall instead.)
fn clear_of_walls(view: &CellView, n: Vec3) -> Vec3 {
    let obj = &view.object;
    let h = obj.half_extents;
    let long = h[geom::long_axis_index(h)];
    let other = {
        let i = thin_axis(h);
        let l = geom::long_axis_index(h);
        h[3 - i - l]
    };
    let tote = tote_of(view);
    let tool = view.tool.pose.pos;
    let mut pos = tool;
    for axis in 0..2 {
        let across = n[axis].abs() * long + n[1 - axis].abs() * other;
        let room = (tote.inner_half[axis] - across - WALL_ROOM).max(0.0);
        pos[axis] = tool[axis].clamp(tote.center[axis] - room, tote.center[axis] + room);
    }
    pos
}

/// Whether the object's long axis (a bottle's axis) lies within about 17° of level.
fn long_axis_level(obj: &ObjectView) -> bool {
    let long = match obj.shape {
        ObjectShape::Cylinder => 2,
        ObjectShape::Cuboid => geom::long_axis_index(obj.half_extents),
    };
    geom::axis(Quat(obj.pose.rot), long)[2].abs() < LEVEL_SIN
}

/// The tote whose floor the object is over: the packing tote once it is there, else the
/// picking tote.
fn tote_of(view: &CellView) -> &ToteView {
    let g = &view.geometry;
    if g.pack_tote.contains_xy(view.object.pose.pos, 0.0) {
        &g.pack_tote
    } else {
        &g.pick_tote
    }
}

/// A tool rotation whose rod runs along `normal` (the cup facing into the face).
fn facing(normal: Vec3) -> Quat {
    Quat::between([0.0, 0.0, 1.0], normal)
}

impl Flip {
    fn is_done(view: &CellView) -> bool {
        let obj = &view.object;
        let g = &view.geometry;
        geom::rest(obj).tilt < FLAT_TILT
            && long_axis_level(obj)
            && geom::speed(obj) < REST_SPEED
            && !view.tool.attached
            && !view.tool.in_contact
            && (g.pick_tote.contains_xy(obj.pose.pos, 0.0)
                || g.pack_tote.contains_xy(obj.pose.pos, 0.0))
    }

    fn advance(&mut self, view: &CellView) {
        let tool = view.tool.pose;
        let obj = &view.object;
        let reached = geom::reached(&tool, &self.target, 0.004, 0.03);
        // Transit waypoints need no precision: moving on before a full stop keeps the path
        // smooth, which is also what a learned policy can imitate without stalling there.
        let near = geom::reached(&tool, &self.target, 0.015, 0.12);
        let next = match self.phase {
            Phase::Approach if near => Some(Phase::Grasp),
            Phase::Grasp if view.tool.attached => Some(Phase::Lift),
            Phase::Lift if near => Some(Phase::BackOff),
            Phase::BackOff if near => Some(Phase::Turn),
            Phase::Turn if reached => Some(Phase::Lower),
            Phase::Lower if reached => Some(Phase::Release(0)),
            Phase::Release(n) if n >= 12 => Some(Phase::Retreat),
            Phase::Release(n) => {
                self.phase = Phase::Release(n + 1);
                None
            }
            _ => None,
        };
        let Some(phase) = next else { return };
        self.phase = phase;
        self.target = match phase {
            Phase::Grasp => {
                let (p, n) = grasp_face(view);
                Pose {
                    pos: geom::sub(p, geom::scale(n, 0.01)),
                    rot: facing(n).0,
                }
            }
            Phase::Lift => {
                let rise = (0.05 - geom::lowest_z(obj)).max(0.0) + 0.04;
                Pose {
                    pos: geom::add(tool.pos, [0.0, 0.0, rise]),
                    rot: tool.rot,
                }
            }
            Phase::BackOff if standing(obj) => {
                // The grasped face's normal points from the box to the cup.
                let i = thin_axis(obj.half_extents);
                let a = geom::axis(Quat(obj.pose.rot), i);
                let n = if geom::dot(a, geom::sub(tool.pos, obj.pose.pos)) < 0.0 {
                    geom::scale(a, -1.0)
                } else {
                    a
                };
                Pose {
                    pos: clear_of_walls(view, n),
                    rot: tool.rot,
                }
            }
            Phase::BackOff => {
                // Away from the nearest wall of the tote the object is in, far enough that
                // turning flat cannot touch it.
                let tote = tote_of(view);
                let d = geom::sub(obj.pose.pos, tote.center);
                let away: Vec3 =
                    if (d[0].abs() / tote.inner_half[0]) > (d[1].abs() / tote.inner_half[1]) {
                        [-d[0].signum(), 0.0, 0.0]
                    } else {
                        [0.0, -d[1].signum(), 0.0]
                    };
                let reach = obj.half_extents.iter().cloned().fold(0.0, f32::max);
                Pose {
                    pos: geom::add(tool.pos, geom::scale(away, reach * 0.6 + 0.04)),
                    rot: tool.rot,
                }
            }
            Phase::Turn => {
                let rod = Quat(tool.rot).rotate([0.0, 0.0, 1.0]);
                let turn = Quat::between(rod, [0.0, 0.0, 1.0]);
                Pose {
                    pos: tool.pos,
                    rot: (turn * Quat(tool.rot)).normalized().0,
                }
            }
            Phase::Lower => {
                let drop = geom::lowest_z(obj) - 0.006;
                Pose {
                    pos: geom::sub(tool.pos, [0.0, 0.0, drop.max(0.0)]),
                    rot: tool.rot,
                }
            }
            Phase::Release(_) => tool,
            Phase::Retreat => Pose {
                pos: [tool.pos[0], tool.pos[1], SAFE_HEIGHT],
                rot: Quat::from_yaw(Quat(tool.rot).yaw()).0,
            },
            Phase::Approach => self.target,
        };
    }
}

impl SkillLogic for Flip {
    fn descriptor(&self) -> Descriptor {
        Descriptor {
            name: "flip",
            version: env!("CARGO_PKG_VERSION"),
            summary: "topple an object leaning on a picking-tote wall, or standing on its end in either tote, so it lies flat",
            segments: &["flip"],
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
        let mut rng = SplitMix::new(seed ^ 0xF11F);
        let tote = &cell.pick_tote;
        let walls: [Vec3; 4] = [
            [1.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0],
        ];
        let n = walls[rng.index(4)];
        let lean = rng.range(LEAN_MIN, LEAN_MAX);
        let wall_half = if n[0].abs() > 0.5 {
            tote.inner_half[1]
        } else {
            tote.inner_half[0]
        };
        let room =
            (wall_half - object.half_extents.iter().cloned().fold(0.0, f32::max) - 0.03).max(0.0);
        let along = rng.range(-room, room);
        let skew = rng.range(-MAX_SKEW, MAX_SKEW);
        let object_pose = leaning_pose(object, tote, n, lean, skew, along);
        let tool_pose = Pose::at([tote.center[0], tote.center[1], SAFE_HEIGHT]);
        Ok(SceneSpec {
            object_pose,
            tool_pose,
            object_in_cup: false,
            goal,
        })
    }

    fn reset(&mut self, view: &CellView) {
        let (p, n) = grasp_face(view);
        self.phase = Phase::Approach;
        self.target = Pose {
            pos: geom::add(p, geom::scale(n, 0.06)),
            rot: facing(n).0,
        };
    }

    fn act(&mut self, view: &CellView) -> ExpertStep {
        self.advance(view);
        let suction = match self.phase {
            Phase::Grasp => 1,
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
        Flip::is_done(view)
    }
}

skill_api::export_skill!(Flip::default);
