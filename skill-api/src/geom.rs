//! Small, dependency-free 3D helpers for writing experts against [`Pose`](crate::Pose).
//!
//! Skills see no physics engine and no linear-algebra crate; these few operations are
//! all the built-in experts need.

use crate::view::{CellView, ObjectShape, ObjectSpec, ObjectView, Pose};

/// A 3-vector.
pub type Vec3 = [f32; 3];

pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn scale(a: Vec3, s: f32) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub fn norm(a: Vec3) -> f32 {
    dot(a, a).sqrt()
}

pub fn normalize(a: Vec3) -> Vec3 {
    let n = norm(a);
    if n > 1e-9 {
        scale(a, 1.0 / n)
    } else {
        [0.0, 0.0, 1.0]
    }
}

/// A unit quaternion `[x, y, z, w]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quat(pub [f32; 4]);

/// Hamilton product `a * b` (apply `b` first).
impl std::ops::Mul for Quat {
    type Output = Quat;

    fn mul(self, o: Quat) -> Quat {
        let [ax, ay, az, aw] = self.0;
        let [bx, by, bz, bw] = o.0;
        Quat([
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ])
    }
}

impl Quat {
    pub const IDENTITY: Quat = Quat([0.0, 0.0, 0.0, 1.0]);

    pub fn from_axis_angle(axis: Vec3, angle: f32) -> Quat {
        let a = normalize(axis);
        let (s, c) = (angle * 0.5).sin_cos();
        Quat([a[0] * s, a[1] * s, a[2] * s, c])
    }

    /// Rotation about `+z`.
    pub fn from_yaw(yaw: f32) -> Quat {
        Quat::from_axis_angle([0.0, 0.0, 1.0], yaw)
    }

    /// The rotation vector (axis × angle) form, as used in actions.
    pub fn to_rotvec(self) -> Vec3 {
        let q = if self.0[3] < 0.0 { self.neg() } else { self };
        let v = [q.0[0], q.0[1], q.0[2]];
        let s = norm(v);
        if s < 1e-8 {
            return scale(v, 2.0);
        }
        let angle = 2.0 * s.atan2(q.0[3]);
        scale(v, angle / s)
    }

    pub fn from_rotvec(r: Vec3) -> Quat {
        let angle = norm(r);
        if angle < 1e-8 {
            return Quat([r[0] * 0.5, r[1] * 0.5, r[2] * 0.5, 1.0]).normalized();
        }
        Quat::from_axis_angle(r, angle)
    }

    fn neg(self) -> Quat {
        Quat([-self.0[0], -self.0[1], -self.0[2], -self.0[3]])
    }

    pub fn normalized(self) -> Quat {
        let n = self.0.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n < 1e-9 {
            Quat::IDENTITY
        } else {
            Quat(self.0.map(|x| x / n))
        }
    }

    pub fn conj(self) -> Quat {
        Quat([-self.0[0], -self.0[1], -self.0[2], self.0[3]])
    }

    pub fn rotate(self, v: Vec3) -> Vec3 {
        let q = [self.0[0], self.0[1], self.0[2]];
        let t = scale(cross(q, v), 2.0);
        add(add(v, scale(t, self.0[3])), cross(q, t))
    }

    /// Angle of the rotation between `self` and `o`, in `[0, π]`.
    pub fn angle_to(self, o: Quat) -> f32 {
        let d = self
            .0
            .iter()
            .zip(o.0.iter())
            .map(|(a, b)| a * b)
            .sum::<f32>()
            .abs();
        2.0 * d.min(1.0).acos()
    }

    /// Heading of the local x axis projected on the floor.
    pub fn yaw(self) -> f32 {
        let x = self.rotate([1.0, 0.0, 0.0]);
        x[1].atan2(x[0])
    }
}

impl Quat {
    /// The rotation whose columns are the given orthonormal, right-handed axes: local x, y and
    /// z map to `x`, `y` and `z`.
    pub fn from_axes(x: Vec3, y: Vec3, z: Vec3) -> Quat {
        let (m00, m11, m22) = (x[0], y[1], z[2]);
        let tr = m00 + m11 + m22;
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            [
                (y[2] - z[1]) / s,
                (z[0] - x[2]) / s,
                (x[1] - y[0]) / s,
                0.25 * s,
            ]
        } else if m00 > m11 && m00 > m22 {
            let s = (1.0 + m00 - m11 - m22).sqrt() * 2.0;
            [
                0.25 * s,
                (y[0] + x[1]) / s,
                (z[0] + x[2]) / s,
                (y[2] - z[1]) / s,
            ]
        } else if m11 > m22 {
            let s = (1.0 + m11 - m00 - m22).sqrt() * 2.0;
            [
                (y[0] + x[1]) / s,
                0.25 * s,
                (z[1] + y[2]) / s,
                (z[0] - x[2]) / s,
            ]
        } else {
            let s = (1.0 + m22 - m00 - m11).sqrt() * 2.0;
            [
                (z[0] + x[2]) / s,
                (z[1] + y[2]) / s,
                0.25 * s,
                (x[1] - y[0]) / s,
            ]
        };
        Quat(q).normalized()
    }

    /// The shortest rotation taking unit vector `from` onto unit vector `to`.
    pub fn between(from: Vec3, to: Vec3) -> Quat {
        let axis = cross(from, to);
        let angle = dot(from, to).clamp(-1.0, 1.0).acos();
        if norm(axis) < 1e-6 {
            return if angle < 1.0 {
                Quat::IDENTITY
            } else {
                Quat::from_axis_angle([1.0, 0.0, 0.0], angle)
            };
        }
        Quat::from_axis_angle(axis, angle)
    }
}

impl From<[f32; 4]> for Quat {
    fn from(q: [f32; 4]) -> Self {
        Quat(q)
    }
}

/// Compose two poses: `a * b` (b expressed in a's frame).
pub fn compose(a: &Pose, b: &Pose) -> Pose {
    let qa = Quat(a.rot);
    Pose {
        pos: add(a.pos, qa.rotate(b.pos)),
        rot: (qa * Quat(b.rot)).normalized().0,
    }
}

/// The inverse of a pose.
pub fn inverse(p: &Pose) -> Pose {
    let qi = Quat(p.rot).conj();
    Pose {
        pos: scale(qi.rotate(p.pos), -1.0),
        rot: qi.0,
    }
}

/// Local axis `i` of a rotation, as a world vector.
pub fn axis(rot: Quat, i: usize) -> Vec3 {
    let mut e = [0.0; 3];
    e[i] = 1.0;
    rot.rotate(e)
}

/// Index of the object's long axis (its largest half extent).
pub fn long_axis_index(half_extents: Vec3) -> usize {
    (0..3)
        .max_by(|&a, &b| half_extents[a].total_cmp(&half_extents[b]))
        .unwrap_or(2)
}

/// How an object lies: the direction that points up out of its top surface, the height
/// of that surface above the object's centre, and its tilt from lying flat (radians).
///
/// A box lies flat when one of its faces is horizontal; a cylinder when its axis is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rest {
    pub up: Vec3,
    pub half_height: f32,
    pub tilt: f32,
}

pub fn rest(obj: &ObjectView) -> Rest {
    let rot = Quat(obj.pose.rot);
    match obj.shape {
        ObjectShape::Cuboid => {
            let mut best = Rest {
                up: [0.0, 0.0, 1.0],
                half_height: obj.half_extents[2],
                tilt: f32::MAX,
            };
            for (i, &h) in obj.half_extents.iter().enumerate() {
                for s in [1.0f32, -1.0] {
                    let w = scale(axis(rot, i), s);
                    let tilt = w[2].clamp(-1.0, 1.0).acos();
                    if tilt < best.tilt {
                        best = Rest {
                            up: w,
                            half_height: h,
                            tilt,
                        };
                    }
                }
            }
            best
        }
        ObjectShape::Cylinder => {
            let a = axis(rot, 2);
            Rest {
                up: [0.0, 0.0, 1.0],
                half_height: obj.half_extents[0],
                tilt: a[2].abs().clamp(0.0, 1.0).asin(),
            }
        }
    }
}

/// Heading on the floor of the object's long axis. An axis has no sign, so the heading is
/// taken in `[-π/4, 3π/4)`: objects square to either wall, and a few tens of degrees off,
/// get headings far from the wrap-around, which keeps learned targets continuous.
pub fn long_axis_yaw(obj: &ObjectView) -> f32 {
    let a = axis(Quat(obj.pose.rot), long_axis_index(obj.half_extents));
    let yaw = a[1].atan2(a[0]);
    let quarter = std::f32::consts::FRAC_PI_4;
    let pi = std::f32::consts::PI;
    if yaw < -quarter {
        yaw + pi
    } else if yaw >= 3.0 * quarter {
        yaw - pi
    } else {
        yaw
    }
}

/// Gaps `(x, y)` between the object's footprint and the walls of the goal corner of the
/// packing tote, metres (negative when it overlaps a wall's line).
pub fn corner_gaps(view: &CellView) -> [f32; 2] {
    let obj = &view.object;
    let [cx, cy] = view.geometry.pack_tote.corner(view.goal);
    let [ex, ey] = footprint(obj);
    let (sx, sy) = view.goal.signs();
    [
        sx * (cx - obj.pose.pos[0]) - ex,
        sy * (cy - obj.pose.pos[1]) - ey,
    ]
}

/// Half sizes along world x and y of the object's footprint.
pub fn footprint(obj: &ObjectView) -> [f32; 2] {
    let rot = Quat(obj.pose.rot);
    let h = obj.half_extents;
    std::array::from_fn(|k| match obj.shape {
        ObjectShape::Cuboid => (0..3).map(|i| (axis(rot, i)[k] * h[i]).abs()).sum(),
        ObjectShape::Cylinder => {
            let a = axis(rot, 2)[k];
            a.abs() * h[2] + h[0] * (1.0 - a * a).max(0.0).sqrt()
        }
    })
}

/// The top point of an object that lies roughly flat: where a cup grasps it from above.
pub fn top_point(obj: &ObjectView) -> Vec3 {
    let r = rest(obj);
    add(obj.pose.pos, [0.0, 0.0, r.half_height / r.up[2].max(0.5)])
}

/// Lowest point of the object above the floor plane z = 0 (from its bounding box).
pub fn lowest_z(obj: &ObjectView) -> f32 {
    let rot = Quat(obj.pose.rot);
    let reach: f32 = (0..3)
        .map(|i| (axis(rot, i)[2] * obj.half_extents[i]).abs())
        .sum();
    obj.pose.pos[2] - reach
}

/// A rotation that lays `object` flat with the given heading of its long axis, and the
/// height of its centre above the floor.
pub fn flat_rotation(object: &ObjectSpec, yaw: f32) -> (Quat, f32) {
    let h = object.half_extents;
    match object.shape {
        // Boxes in the catalogue have their thinnest side along local z.
        ObjectShape::Cuboid => {
            let long = long_axis_index(h);
            let base = if long == 0 {
                Quat::IDENTITY
            } else {
                Quat::from_yaw(-std::f32::consts::FRAC_PI_2)
            };
            (Quat::from_yaw(yaw) * base, h[2])
        }
        // A bottle lies on its side: its axis (local z) turned onto the floor.
        ObjectShape::Cylinder => {
            let side = Quat::from_axis_angle([0.0, 1.0, 0.0], std::f32::consts::FRAC_PI_2);
            (Quat::from_yaw(yaw) * side, h[0])
        }
    }
}

/// Linear speed of the object.
pub fn speed(obj: &ObjectView) -> f32 {
    norm(obj.lin_vel)
}

/// Whether the tool is within `pos_tol` metres and `ang_tol` radians of `target`.
pub fn reached(tool: &Pose, target: &Pose, pos_tol: f32, ang_tol: f32) -> bool {
    norm(sub(tool.pos, target.pos)) <= pos_tol
        && Quat(tool.rot).angle_to(Quat(target.rot)) <= ang_tol
}

/// Wrap an angle into `(-π, π]`.
pub fn wrap_angle(a: f32) -> f32 {
    let mut a = a % std::f32::consts::TAU;
    if a > std::f32::consts::PI {
        a -= std::f32::consts::TAU;
    } else if a <= -std::f32::consts::PI {
        a += std::f32::consts::TAU;
    }
    a
}

/// Smallest rotation about z that brings `yaw` onto a multiple of 90°.
pub fn yaw_to_square(yaw: f32) -> f32 {
    let q = std::f32::consts::FRAC_PI_2;
    let r = yaw - (yaw / q).round() * q;
    -r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotvec_round_trip() {
        let q = Quat::from_axis_angle([0.3, -0.2, 0.9], 1.3);
        let back = Quat::from_rotvec(q.to_rotvec());
        assert!(q.angle_to(back) < 1e-4);
    }

    #[test]
    fn compose_inverse_is_identity() {
        let p = Pose {
            pos: [0.1, 0.2, 0.3],
            rot: Quat::from_yaw(0.7).0,
        };
        let i = compose(&p, &inverse(&p));
        assert!(norm(i.pos) < 1e-5);
        assert!(Quat(i.rot).angle_to(Quat::IDENTITY) < 1e-3);
    }

    #[test]
    fn yaw_to_square_is_smallest() {
        assert!((yaw_to_square(0.2) + 0.2).abs() < 1e-6);
        assert!((yaw_to_square(1.4) - (std::f32::consts::FRAC_PI_2 - 1.4)).abs() < 1e-6);
    }
}
