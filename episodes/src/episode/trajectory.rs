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
/// How far the tool lifts at most once every skill is done, and how much more at each
/// look that finds it still touching (metres).
pub const RETREAT: f32 = 0.05;
const RETREAT_STEP: f32 = 0.01;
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
    /// A [`retreat`](Self::retreat): the tool waiting clear once every skill is done, and
    /// how far the retreats have lifted it.
    retreating: bool,
    lifted: f32,
}

impl Trajectory {
    pub fn new(waypoints: Vec<Action>, hold: usize) -> Trajectory {
        Trajectory {
            waypoints,
            hold: hold.max(1),
            at: 0,
            held: 0,
            probe: 0.0,
            retreating: false,
            lifted: 0.0,
        }
    }

    /// Nothing left to do: the cup off, the tool waits where it is for `steps` steps, and
    /// while it still touches what it let go, each retreat lifts it [`RETREAT_STEP`] more
    /// (at most [`RETREAT`] in all). Lifting any further than that would carry the tool out
    /// of where the demonstrations ended, and the progress it reads with it (ProGSS then runs
    /// the last skill again and it touches the object once more).
    pub fn retreat(previous: Option<&Trajectory>, tool: &ToolView, steps: usize) -> Trajectory {
        let (mut clear, mut lifted) = match previous.filter(|t| t.retreating) {
            Some(t) => (*t.last().expect("a retreat has a waypoint"), t.lifted),
            None => (
                Action {
                    target: tool.pose,
                    suction: -1,
                },
                0.0,
            ),
        };
        if tool.in_contact && lifted + RETREAT_STEP <= RETREAT + 1e-4 {
            clear.target.pos[2] += RETREAT_STEP;
            lifted += RETREAT_STEP;
        }
        Trajectory {
            retreating: true,
            lifted,
            ..Trajectory::new(vec![clear; steps.max(1)], 1)
        }
    }

    /// Whether waypoint `k` is the lowest of a suction descent: the suction on, the one
    /// before higher, and the path after it rising [`RISE`] above it before it goes any
    /// lower. A learnt descent's bottom is rounded: the waypoints just after it may rise by
    /// a millimetre at a time, so the next one alone cannot tell.
    fn descent_bottom(&self, k: usize) -> bool {
        let z = |k: usize| self.waypoints[k].target.pos[2];
        if self.waypoints[k].suction <= 0 || (k > 0 && z(k - 1) <= z(k)) {
            return false;
        }
        for j in k + 1..self.waypoints.len() {
            if z(j) < z(k) {
                return false;
            }
            if z(j) > z(k) + RISE {
                return true;
            }
        }
        false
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

    #[test]
    fn a_retreat_waits_clear_and_lifts_only_while_touching() {
        let touching = |z: f32| ToolView {
            in_contact: true,
            ..tool([0.0, 0.0, z], false)
        };
        // Clear of everything: the cup off, where the tool is.
        let free = Trajectory::retreat(None, &tool([0.0, 0.0, 0.10], false), 5);
        assert_eq!(free.last().unwrap().target.pos[2], 0.10);
        assert_eq!(free.last().unwrap().suction, -1);
        // Touching: a step up at each look, never past RETREAT in all.
        let mut t = Trajectory::retreat(None, &touching(0.10), 5);
        assert!((t.last().unwrap().target.pos[2] - (0.10 + RETREAT_STEP)).abs() < 1e-6);
        for _ in 0..10 {
            t = Trajectory::retreat(Some(&t), &touching(0.2), 5);
        }
        assert!((t.last().unwrap().target.pos[2] - (0.10 + RETREAT)).abs() < 1e-5);
        // Clear again: the next waits where the last went, wherever the tool has got to.
        let next = Trajectory::retreat(Some(&t), &tool([0.0, 0.0, 0.3], false), 5);
        assert_eq!(
            next.last().unwrap().target.pos,
            t.last().unwrap().target.pos
        );
        // After a skill's trajectory it starts from where that left the tool.
        let skill = Trajectory::new(vec![at(0.0)], 3);
        let after = Trajectory::retreat(Some(&skill), &tool([0.0, 0.0, 0.2], false), 5);
        assert_eq!(after.last().unwrap().target.pos[2], 0.2);
    }

    #[test]
    fn a_rounded_descent_bottom_is_found_where_the_path_turns_up() {
        let point = |z: f32| Action {
            target: Pose::at([0.0, 0.0, z]),
            suction: 1,
        };
        let zs = [0.10, 0.08, 0.072, 0.072, 0.073, 0.074, 0.078, 0.09];
        let t = Trajectory::new(zs.iter().map(|&z| point(z)).collect(), 10);
        let bottoms: Vec<usize> = (0..zs.len()).filter(|&k| t.descent_bottom(k)).collect();
        assert_eq!(bottoms, vec![2]);
        // A path that only goes down, or stops at its lowest, has no bottom to probe from.
        let down = Trajectory::new([0.1, 0.09, 0.08].map(point).to_vec(), 10);
        assert!((0..3).all(|k| !down.descent_bottom(k)));
    }
}
