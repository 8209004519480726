//! The physical cell: two totes, a kinematic suction tool and one object, in rapier3d.

use rapier3d::prelude::*;
use skill_api::{
    Action, CellGeometry, CellView, Corner, ObjectShape, ObjectSpec, ObjectView, SceneSpec,
    ToolLimits, ToolView, ToteView,
};

/// Version of the cell's geometry and physics. Datasets record it; a dataset made by
/// another cell version is refused, since its observations would not match.
pub const CELL_VERSION: &str = "must-cell/5";

/// Control steps the object is left to settle before an episode starts.
const SETTLE_STEPS: usize = 30;

/// Radius of the suction cup.
const CUP_RADIUS: f32 = 0.02;
const CUP_HALF_HEIGHT: f32 = 0.005;
const ROD_RADIUS: f32 = 0.008;
const ROD_LENGTH: f32 = 0.35;
const TOTE_FRICTION: f32 = 0.9;
const FLOOR_THICKNESS: f32 = 0.02;

/// Where the tool may go: a box around both totes.
const WORKSPACE_MIN: [f32; 3] = [-0.65, -0.32, 0.0];
const WORKSPACE_MAX: [f32; 3] = [0.65, 0.32, 0.6];

/// Whether a tool at `pos` stands within `margin` (metres) of the workspace's limits,
/// where the cell holds it however far past them it is sent. No expert goes there: the
/// lowest limit is the totes' floors, which a cup only reaches past the object it should
/// have gripped, and the others lie 10 cm or more outside the totes' walls.
pub fn at_workspace_edge(pos: [f32; 3], margin: f32) -> bool {
    (0..2).any(|i| pos[i] < WORKSPACE_MIN[i] + margin || pos[i] > WORKSPACE_MAX[i] - margin)
}

/// An object farther than this from the origin, or faster than the speed below, has exploded.
const MAX_OBJECT_DISTANCE: f32 = 3.0;
const MAX_OBJECT_SPEED: f32 = 30.0;
/// How far the tool may press an object it touches or holds down into the tote under it,
/// metres. The experts press a few millimetres to seat a cup or set an object down; beyond
/// this the tool yields, as a force-limited arm with a compliant cup does, instead of
/// crushing the object through the floor (which a kinematic tool would, explosively).
const PRESS_LIMIT: f32 = 0.012;

/// Where the tool yields sideways: with the held object's footprint this far from a wall
/// (metres). Short of contact, so that nothing is pressed into the wall to spring back
/// (a bottle would roll away) when the cup lets go.
const WALL_YIELD_GAP: f32 = 0.002;
/// Largest misalignment (radians, about 15°) that a held object pressed against a wall
/// squares itself from: the compliant cup and wrist give way in yaw to the wall's torque on
/// the leading corner. Farther off, the corner digs in and the tool simply stops.
const SQUARE_YIELD_MAX: f32 = 0.26;

/// The cell's fixed geometry (both totes, the tool's limits, the control period).
pub fn geometry() -> CellGeometry {
    let tote = |x: f32| ToteView {
        center: [x, 0.0, 0.0],
        inner_half: [0.25, 0.20],
        wall_height: 0.18,
        wall_thickness: 0.02,
    };
    CellGeometry {
        pick_tote: tote(-0.32),
        pack_tote: tote(0.32),
        limits: ToolLimits {
            max_lin_speed: 0.4,
            max_ang_speed: 2.0,
        },
        dt: 1.0 / 60.0,
    }
}

/// A plain start: `object` lying flat in the middle of the picking tote with its long axis at
/// `yaw`, the tool 0.3 m up above it. For benchmarks and tests of the cell itself.
pub fn flat_scene(object: &ObjectSpec, yaw: f32, goal: Corner) -> SceneSpec {
    let g = geometry();
    let (rot, h) = skill_api::geom::flat_rotation(object, yaw);
    let [x, y, z] = g.pick_tote.center;
    SceneSpec {
        object_pose: skill_api::Pose {
            pos: [x, y, z + h + 0.002],
            rot: rot.0,
        },
        tool_pose: skill_api::Pose::at([x, y, z + 0.3]),
        object_in_cup: false,
        goal,
    }
}

/// Why an episode ended early without the task done.
#[derive(Clone, Debug, PartialEq)]
pub enum Fault {
    /// A body's state became NaN or infinite.
    NonFinite(&'static str),
    /// The object flew off or moved impossibly fast.
    Exploded { distance: f32, speed: f32 },
}

impl std::fmt::Display for Fault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Fault::NonFinite(what) => write!(f, "the {what} state became non-finite"),
            Fault::Exploded { distance, speed } => write!(
                f,
                "the object exploded ({distance:.2} m from the origin at {speed:.1} m/s)"
            ),
        }
    }
}

/// Handles of the colliders a camera may see, to tell them apart in a mask.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Handles {
    pub tool_body: RigidBodyHandle,
    pub cup: ColliderHandle,
    pub rod: ColliderHandle,
    pub object_body: RigidBodyHandle,
    pub object: ColliderHandle,
}

/// One episode's physical world.
pub struct Cell {
    pub(crate) world: PhysicsWorld,
    pub(crate) handles: Handles,
    geometry: CellGeometry,
    object: ObjectSpec,
    goal: Corner,
    suction_on: bool,
    joint: Option<ImpulseJointHandle>,
    in_contact: bool,
    step: u64,
    fault: Option<Fault>,
    /// The pose the tool was commanded to in the last step (the target after the speed and
    /// press limits, before the sideways yield at a wall).
    last_command: Pose,
    /// How far the tool has pressed down since it began pushing the object into the tote.
    pressed: f32,
    /// Suction fails (does not switch on) before this step: see [`Cell::drop_object`].
    suction_fails_until: u64,
    /// What each camera sees of the static cell (totes and floor), pick then pack: it never
    /// moves, so a render casts its rays only against the object and the tool.
    pub(crate) backdrop: std::sync::OnceLock<[super::camera::Backdrop; 2]>,
}

fn to_glam_pose(p: &skill_api::Pose) -> Pose {
    let [x, y, z, w] = p.rot;
    let q = Rotation::from_xyzw(x, y, z, w).normalize();
    Pose::from_parts(Vector::from_array(p.pos), q)
}

fn to_api_pose(p: &Pose) -> skill_api::Pose {
    skill_api::Pose {
        pos: p.translation.to_array(),
        rot: p.rotation.to_array(),
    }
}

/// A cylinder along local z (rapier's cylinders run along y).
fn z_cylinder(half_height: f32, radius: f32, center_z: f32) -> ColliderBuilder {
    ColliderBuilder::cylinder(half_height, radius).position(Pose::from_parts(
        Vector::new(0.0, 0.0, center_z),
        Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
    ))
}

fn add_tote(world: &mut PhysicsWorld, tote: &ToteView) {
    let [cx, cy, cz] = tote.center;
    let [hx, hy] = tote.inner_half;
    let (t, h) = (tote.wall_thickness, tote.wall_height);
    let body = world.insert_body(RigidBodyBuilder::fixed().translation(Vector::new(cx, cy, cz)));
    let mut part = |half: [f32; 3], at: [f32; 3]| {
        let c = ColliderBuilder::cuboid(half[0], half[1], half[2])
            .translation(Vector::from_array(at))
            .friction(TOTE_FRICTION);
        world.insert_collider(c, Some(body));
    };
    part(
        [hx + t, hy + t, FLOOR_THICKNESS * 0.5],
        [0.0, 0.0, -FLOOR_THICKNESS * 0.5],
    );
    part([t * 0.5, hy + t, h * 0.5], [-(hx + t * 0.5), 0.0, h * 0.5]);
    part([t * 0.5, hy + t, h * 0.5], [hx + t * 0.5, 0.0, h * 0.5]);
    part([hx, t * 0.5, h * 0.5], [0.0, -(hy + t * 0.5), h * 0.5]);
    part([hx, t * 0.5, h * 0.5], [0.0, hy + t * 0.5, h * 0.5]);
}

fn object_collider(spec: &ObjectSpec) -> ColliderBuilder {
    let [hx, hy, hz] = spec.half_extents;
    let (builder, volume) = match spec.shape {
        ObjectShape::Cuboid => (ColliderBuilder::cuboid(hx, hy, hz), 8.0 * hx * hy * hz),
        ObjectShape::Cylinder => (
            z_cylinder(hz, hx, 0.0),
            std::f32::consts::PI * hx * hx * 2.0 * hz,
        ),
    };
    builder.density(spec.mass / volume).friction(spec.friction)
}

impl Cell {
    /// Build the cell with `object` placed as `scene` says, and let it settle.
    pub fn new(object: &ObjectSpec, scene: &SceneSpec) -> Cell {
        let geometry = geometry();
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = geometry.dt;
        world.integration_parameters.num_solver_iterations = 8;
        add_tote(&mut world, &geometry.pick_tote);
        add_tote(&mut world, &geometry.pack_tote);

        let tool_body = world.insert_body(
            RigidBodyBuilder::kinematic_position_based().pose(to_glam_pose(&scene.tool_pose)),
        );
        let cup = world.insert_collider(
            z_cylinder(CUP_HALF_HEIGHT, CUP_RADIUS, CUP_HALF_HEIGHT).friction(1.0),
            Some(tool_body),
        );
        let rod = world.insert_collider(
            z_cylinder(
                ROD_LENGTH * 0.5,
                ROD_RADIUS,
                2.0 * CUP_HALF_HEIGHT + ROD_LENGTH * 0.5,
            ),
            Some(tool_body),
        );
        let object_body = world.insert_body(
            RigidBodyBuilder::dynamic()
                .pose(to_glam_pose(&scene.object_pose))
                .can_sleep(false)
                .ccd_enabled(true),
        );
        let object_collider = world.insert_collider(object_collider(object), Some(object_body));

        let mut cell = Cell {
            world,
            handles: Handles {
                tool_body,
                cup,
                rod,
                object_body,
                object: object_collider,
            },
            geometry,
            object: object.clone(),
            goal: scene.goal,
            suction_on: false,
            joint: None,
            in_contact: false,
            step: 0,
            fault: None,
            last_command: to_glam_pose(&scene.tool_pose),
            pressed: 0.0,
            suction_fails_until: 0,
            backdrop: std::sync::OnceLock::new(),
        };
        if scene.object_in_cup {
            cell.suction_on = true;
            cell.attach();
        }
        let hold = Action {
            target: scene.tool_pose,
            suction: 0,
        };
        for _ in 0..SETTLE_STEPS {
            cell.step(&hold);
        }
        cell.step = 0;
        cell
    }

    pub fn geometry(&self) -> &CellGeometry {
        &self.geometry
    }

    pub fn object(&self) -> &ObjectSpec {
        &self.object
    }

    pub fn goal(&self) -> Corner {
        self.goal
    }

    /// Control steps since the episode began.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// The fault that ended this episode, if any. Once set, [`step`](Cell::step) does nothing.
    pub fn fault(&self) -> Option<&Fault> {
        self.fault.as_ref()
    }

    /// The pose the tool was actually commanded to in the last step: the action's target
    /// after the workspace clip and the speed limits. This is what datasets record as the
    /// action, as a robot logs its commanded poses at the control rate.
    pub fn last_command(&self) -> skill_api::Pose {
        to_api_pose(&self.last_command)
    }

    /// Whether suction is on after the last step. Datasets record this level as the suction
    /// action rather than the experts' on/off/keep commands: a level is what a policy can
    /// imitate, where a one-step "switch on" pulse is averaged away.
    pub fn suction_on(&self) -> bool {
        self.suction_on
    }

    /// Whether the tool touched the object in the last step (always while attached).
    pub fn in_contact(&self) -> bool {
        self.in_contact
    }

    fn tool_pose(&self) -> Pose {
        *self.world.bodies[self.handles.tool_body].position()
    }

    /// Move the tool one control step toward `action.target` under its speed limits, apply
    /// the suction command, and advance the physics.
    pub fn step(&mut self, action: &Action) {
        if self.fault.is_some() {
            return;
        }
        let current = self.tool_pose();
        let mut next = self.limited_target(&current, action);
        // Force limit: while the tool bears on the object and the object on a tote, the tool
        // goes down at most PRESS_LIMIT further.
        let bearing = (self.joint.is_some() || self.touching(self.handles.cup)) && self.grounded();
        if bearing {
            let down = (current.translation.z - next.translation.z).max(0.0);
            let allowed = (PRESS_LIMIT - self.pressed).max(0.0);
            if down > allowed {
                next.translation.z = current.translation.z - allowed;
            }
            self.pressed += down.min(allowed);
        } else {
            self.pressed = 0.0;
        }
        // Recorded before the sideways yield below: a demonstration that leans the object on
        // a wall records the lean, so a learned slide aims past the wall and the wall, not the
        // policy's precision, ends it.
        self.last_command = next;
        if self.joint.is_some() {
            let obj = self.view().object;
            let (translation, blocked) = self.yield_at_walls(&obj, &current, next.translation);
            next.translation = translation;
            next.rotation = self.square_at_walls(&obj, current.rotation, next.rotation, blocked);
        }
        self.world.bodies[self.handles.tool_body].set_next_kinematic_position(next);

        match action.suction {
            s if s > 0 => self.suction_on = self.step >= self.suction_fails_until,
            s if s < 0 => {
                self.suction_on = false;
                self.detach();
            }
            _ => {}
        }

        self.world.step();
        self.step += 1;

        let cup_touch = self.touching(self.handles.cup);
        if self.suction_on && self.joint.is_none() && cup_touch {
            self.attach();
        }
        self.in_contact = self.joint.is_some() || cup_touch || self.touching(self.handles.rod);
        self.fault = self.check_health();
    }

    /// The pose the tool reaches this step: toward the target, clipped to the workspace and
    /// to the speed limits. A non-finite target leaves the tool where it is.
    fn limited_target(&self, current: &Pose, action: &Action) -> Pose {
        let t = action.target;
        if !t.pos.iter().chain(t.rot.iter()).all(|v| v.is_finite()) {
            return *current;
        }
        let mut target = to_glam_pose(&t);
        if !target.rotation.is_finite() {
            target.rotation = current.rotation;
        }
        let clamped = Vector::from_array(std::array::from_fn(|i| {
            target.translation[i].clamp(WORKSPACE_MIN[i], WORKSPACE_MAX[i])
        }));
        let dt = self.geometry.dt;
        let max_step = self.geometry.limits.max_lin_speed * dt;
        let delta = clamped - current.translation;
        let delta = if delta.length() > max_step {
            delta * (max_step / delta.length())
        } else {
            delta
        };
        let max_turn = self.geometry.limits.max_ang_speed * dt;
        let angle = current.rotation.angle_between(target.rotation);
        let rotation = if angle > max_turn {
            current.rotation.slerp(target.rotation, max_turn / angle)
        } else {
            target.rotation
        };
        Pose::from_parts(current.translation + delta, rotation.normalize())
    }

    /// Sideways force limit: while the tool holds the object low in a tote, the tool stops
    /// where the object's footprint comes within `WALL_YIELD_GAP` of a wall instead of
    /// driving it in (a kinematic tool would push it through, explosively), as a
    /// force-limited arm with a compliant cup does. Moving away from a wall is never held
    /// back. Also returns how far the command pressed on past the walls (metres, summed
    /// over both axes).
    fn yield_at_walls(&self, obj: &ObjectView, current: &Pose, next: Vector) -> (Vector, f32) {
        let [ex, ey] = skill_api::geom::footprint(obj);
        let lowest = skill_api::geom::lowest_z(obj);
        let p = obj.pose.pos;
        let mut out = next;
        let mut blocked = 0.0;
        for tote in [&self.geometry.pick_tote, &self.geometry.pack_tote] {
            let (c, h) = (tote.center, tote.inner_half);
            let inside = (p[0] - c[0]).abs() < h[0] && (p[1] - c[1]).abs() < h[1];
            if !inside || lowest > c[2] + tote.wall_height {
                continue;
            }
            for (i, e) in [(0, ex), (1, ey)] {
                let room_up = (c[i] + h[i] - WALL_YIELD_GAP - e - p[i]).max(0.0);
                let room_down = (c[i] - h[i] + WALL_YIELD_GAP + e - p[i]).min(0.0);
                let d = next[i] - current.translation[i];
                out[i] = current.translation[i] + d.clamp(room_down, room_up);
                blocked += (d - d.clamp(room_down, room_up)).abs();
            }
        }
        (out, blocked)
    }

    /// Yaw compliance at a wall: a held object whose command presses it on into a wall
    /// (`blocked` metres this step) turns toward square, as a box pushed into a wall by a
    /// compliant cup pivots about its leading corner until it lies flush. The turn is the
    /// press over the lever (the object's long half size), or the commanded turn if that is
    /// toward square and larger, within the tool's turning speed and never past square; a
    /// commanded turn away from square is held back by the wall. Nothing changes where
    /// nothing presses or the object is far off square.
    fn square_at_walls(
        &self,
        obj: &ObjectView,
        current: Rotation,
        next: Rotation,
        blocked: f32,
    ) -> Rotation {
        if blocked <= 0.0 {
            return next;
        }
        let off = skill_api::geom::yaw_to_square(skill_api::geom::long_axis_yaw(obj));
        if off.abs() > SQUARE_YIELD_MAX {
            return next;
        }
        // The commanded change, split into its turn about the vertical and the rest.
        let change = next * current.inverse();
        let commanded = 2.0 * change.z.atan2(change.w);
        let commanded = skill_api::geom::wrap_angle(commanded);
        let rest = Rotation::from_rotation_z(-commanded) * change;
        let h = obj.half_extents;
        let lever = h[skill_api::geom::long_axis_index(h)].max(0.01);
        let max_turn = self.geometry.limits.max_ang_speed * self.geometry.dt;
        let toward = if commanded * off > 0.0 {
            commanded.abs()
        } else {
            0.0
        };
        let turn = off.abs().min((blocked / lever).max(toward)).min(max_turn);
        (Rotation::from_rotation_z(turn.copysign(off)) * rest * current).normalize()
    }

    /// Whether the object rests on a tote floor: its lowest point is within a few
    /// millimetres of it. (Geometric, because a resting body's floor contact is not always
    /// in the narrow phase's pairs once it sleeps.)
    fn grounded(&self) -> bool {
        let floor = self.geometry.pick_tote.center[2].max(self.geometry.pack_tote.center[2]);
        skill_api::geom::lowest_z(&self.view().object) < floor + 0.004
    }

    fn touching(&self, tool_part: ColliderHandle) -> bool {
        self.world
            .contact_pair(tool_part, self.handles.object)
            .is_some_and(|p| p.has_any_active_contact())
    }

    /// Hold the object where it is now relative to the cup, by a fixed joint.
    fn attach(&mut self) {
        let tool = self.tool_pose();
        let obj = *self.world.bodies[self.handles.object_body].position();
        let joint = FixedJointBuilder::new()
            .local_frame1(Pose::IDENTITY)
            .local_frame2(obj.inverse() * tool)
            .contacts_enabled(false);
        self.joint = Some(self.world.insert_impulse_joint(
            self.handles.tool_body,
            self.handles.object_body,
            joint,
        ));
    }

    fn detach(&mut self) {
        if let Some(j) = self.joint.take() {
            self.world.remove_impulse_joint(j);
        }
    }

    fn check_health(&self) -> Option<Fault> {
        // rapier neutralises a body whose state went non-finite (resets and disables it) and
        // reports it in its quarantine; for an episode that is a failure all the same.
        let q = self.world.quarantine();
        if !q.bodies().is_empty() || !q.colliders().is_empty() {
            let what = if q.bodies().contains(&self.handles.object_body) {
                "object"
            } else {
                "tool"
            };
            return Some(Fault::NonFinite(what));
        }
        let body = &self.world.bodies[self.handles.object_body];
        let p = body.position();
        if !p.translation.is_finite() || !p.rotation.is_finite() {
            return Some(Fault::NonFinite("object"));
        }
        if !body.linvel().is_finite() || !body.angvel().is_finite() {
            return Some(Fault::NonFinite("object velocity"));
        }
        let distance = p.translation.length();
        let speed = body.linvel().length();
        if distance > MAX_OBJECT_DISTANCE || speed > MAX_OBJECT_SPEED {
            return Some(Fault::Exploded { distance, speed });
        }
        None
    }

    /// The read-only view handed to skills.
    pub fn view(&self) -> CellView {
        let body = &self.world.bodies[self.handles.object_body];
        CellView {
            step: self.step,
            geometry: self.geometry,
            tool: ToolView {
                pose: to_api_pose(&self.tool_pose()),
                suction_on: self.suction_on,
                attached: self.joint.is_some(),
                in_contact: self.in_contact,
                cup_radius: CUP_RADIUS,
            },
            object: ObjectView {
                shape: self.object.shape,
                half_extents: self.object.half_extents,
                pose: to_api_pose(body.position()),
                lin_vel: body.linvel().to_array(),
                ang_vel: body.angvel().to_array(),
            },
            goal: self.goal,
        }
    }

    /// Put the object somewhere else mid-episode (the disturbance experiment), releasing it.
    pub fn teleport_object(&mut self, pose: &skill_api::Pose) {
        self.detach();
        self.suction_on = false;
        let body = &mut self.world.bodies[self.handles.object_body];
        body.set_position(to_glam_pose(pose), true);
        body.set_linvel(Vector::ZERO, true);
        body.set_angvel(Vector::ZERO, true);
    }

    /// The cup lets go of the object (the disturbance experiment): it is released, and
    /// suction fails for the next `steps` steps, so that the object falls clear of the cup
    /// whatever the suction command.
    pub fn drop_object(&mut self, steps: u64) {
        self.detach();
        self.suction_on = false;
        self.suction_fails_until = self.step + steps;
    }

    /// Make the object's state non-finite: used by tests of the fault path.
    #[doc(hidden)]
    pub fn poison_object_for_test(&mut self) {
        let body = &mut self.world.bodies[self.handles.object_body];
        body.set_linvel(Vector::splat(f32::NAN), true);
    }
}
