//! The rest of a skill from one look (`eval --control open-loop`). The rows of a head made by
//! `must open-loop` are the rest of the skill's demonstrated path, resampled evenly onto
//! them; run open loop they are waypoints, each held until the tool has reached it, as a
//! robot's trajectory is executed to goal tolerances. A waypoint the tool cannot reach (a
//! descent into the object the cup grips, a push against the wall) is held for a bounded
//! number of steps, so what the demonstrations timed by touch waits for the touch.
//!
//! A suction approach is a guarded move, as a robot's suction grasp is: at the lowest
//! waypoint of a descent with the suction on and nothing gripped, the tool goes on down
//! (at most [`MAX_PROBE`]) until the cup grips. A path learnt from demonstrations rounds off
//! the descent's sharp bottom by a centimetre or so, which is the difference between a
//! grip and a miss; looking once, the policy cannot correct it, the cup's vacuum can.

use skill_api::geom;
use skill_api::{Action, ToolView};

/// A waypoint is reached within these (metres, radians).
const REACHED_POSITION: f32 = 0.004;
const REACHED_ROTATION: f32 = 0.05;
/// How far below a descent's lowest waypoint the guarded approach goes, and how much
/// further each step (metres).
pub const MAX_PROBE: f32 = 0.03;
const PROBE_STEP: f32 = 0.003;
/// How far the tool lifts once every skill is done (metres).
pub const RETREAT: f32 = 0.05;
/// A waypoint is a descent's lowest when the next one is this much higher (metres).
const RISE: f32 = 0.002;

/// A trajectory being run: its waypoints (world actions), the one held now and for how
/// many steps, and the most steps one is held.
pub(crate) struct Trajectory {
    waypoints: Vec<Action>,
    hold: usize,
    at: usize,
    held: usize,
    /// How far below the waypoint held the guarded approach has gone.
    probe: f32,
}

impl Trajectory {
    pub fn new(waypoints: Vec<Action>, hold: usize) -> Trajectory {
        Trajectory {
            waypoints,
            hold: hold.max(1),
            at: 0,
            held: 0,
            probe: 0.0,
        }
    }

    /// Nothing left to do: the cup off, the tool lifts [`RETREAT`] clear of what it last
    /// touched and waits there, for `steps` steps.
    pub fn retreat(tool: &ToolView, steps: usize) -> Trajectory {
        let mut clear = Action {
            target: tool.pose,
            suction: -1,
        };
        clear.target.pos[2] += RETREAT;
        Trajectory::new(vec![clear; steps.max(1)], 1)
    }

    /// Whether waypoint `k` is the lowest of a suction descent: the suction on, the next
    /// waypoint higher, the one before not lower.
    fn descent_bottom(&self, k: usize) -> bool {
        let z = |k: usize| self.waypoints[k].target.pos[2];
        self.waypoints[k].suction > 0
            && self
                .waypoints
                .get(k + 1)
                .is_some_and(|_| z(k + 1) > z(k) + RISE)
            && (k == 0 || z(k - 1) >= z(k))
    }

    /// Whether the last waypoint has been held to its end (the model looks again).
    pub fn done(&self) -> bool {
        self.at >= self.waypoints.len()
    }

    /// The action for this step with the tool at `tool`, moving on to the next waypoint once
    /// the one held has been run for a step and reached (or held as long as allowed).
    /// `None` once the trajectory is done.
    pub fn action(&mut self, tool: &ToolView) -> Option<Action> {
        while let Some(&w) = self.waypoints.get(self.at) {
            if self.descent_bottom(self.at) && !tool.attached && self.probe < MAX_PROBE {
                // The guarded approach: on down until the cup grips.
                let reached =
                    geom::reached(&tool.pose, &w.target, REACHED_POSITION, REACHED_ROTATION);
                if reached || self.probe > 0.0 || self.held >= self.hold {
                    self.probe += PROBE_STEP;
                }
                self.held += 1;
                let mut probing = w;
                probing.target.pos[2] -= self.probe;
                return Some(probing);
            }
            let reached = geom::reached(&tool.pose, &w.target, REACHED_POSITION, REACHED_ROTATION);
            if (self.held >= 1 && reached) || self.held >= self.hold || self.probe > 0.0 {
                self.at += 1;
                self.held = 0;
                self.probe = 0.0;
                continue;
            }
            self.held += 1;
            return Some(w);
        }
        None
    }

    /// The last waypoint: held on while the look after the trajectory falls due.
    pub fn last(&self) -> Option<&Action> {
        self.waypoints.last()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skill_api::Pose;

    fn at(x: f32) -> Action {
        Action {
            target: Pose::at([x, 0.0, 0.0]),
            suction: 1,
        }
    }

    fn tool(pos: [f32; 3], attached: bool) -> ToolView {
        ToolView {
            pose: Pose::at(pos),
            suction_on: true,
            attached,
            in_contact: attached,
            cup_radius: 0.02,
        }
    }

    #[test]
    fn a_waypoint_is_held_until_reached_or_for_at_most_its_hold() {
        let mut t = Trajectory::new(vec![at(0.0), at(1.0)], 3);
        let here = tool([0.0, 0.0, 0.0], false);
        // Reached from the start: run for one step, then the next.
        assert_eq!(t.action(&here).unwrap().target.pos[0], 0.0);
        assert_eq!(t.action(&here).unwrap().target.pos[0], 1.0);
        // Never reached: held 3 steps in all, then the trajectory is done.
        assert_eq!(t.action(&here).unwrap().target.pos[0], 1.0);
        assert_eq!(t.action(&here).unwrap().target.pos[0], 1.0);
        assert!(!t.done());
        assert!(t.action(&here).is_none());
        assert!(t.done());
        assert_eq!(t.last().unwrap().target.pos[0], 1.0);
    }

    #[test]
    fn a_suction_descent_goes_on_down_from_its_lowest_waypoint_until_the_cup_grips() {
        let point = |z: f32| Action {
            target: Pose::at([0.0, 0.0, z]),
            suction: 1,
        };
        let mut t = Trajectory::new(vec![point(0.10), point(0.07), point(0.20)], 10);
        assert_eq!(
            t.action(&tool([0.0, 0.0, 0.10], false)).unwrap().target.pos[2],
            0.10
        );
        // On to the bottom waypoint; reached and not gripping, the target sinks below it
        // step by step.
        assert_eq!(
            t.action(&tool([0.0, 0.0, 0.10], false)).unwrap().target.pos[2],
            0.07
        );
        let first = t.action(&tool([0.0, 0.0, 0.07], false)).unwrap().target.pos[2];
        let second = t
            .action(&tool([0.0, 0.0, 0.067], false))
            .unwrap()
            .target
            .pos[2];
        assert!(first < 0.07 && second < first, "{first} {second}");
        // Gripped: on to the lift.
        let lift = t.action(&tool([0.0, 0.0, 0.064], true)).unwrap();
        assert_eq!(lift.target.pos[2], 0.20);
    }
}
