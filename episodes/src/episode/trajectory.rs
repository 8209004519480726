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
//! grip and a miss; looking once, the policy cannot correct it, the cup's vacuum can. A
//! slide's end is guarded the same way ([`Slide`]): on until the tool stalls.

use skill_api::geom;
use skill_api::{Action, ToolView};

/// A waypoint is reached within these (metres, radians).
const REACHED_POSITION: f32 = 0.004;
const REACHED_ROTATION: f32 = 0.05;
/// How far below a descent's lowest waypoint the guarded approach goes, and how much
/// further each step (metres).
pub const MAX_PROBE: f32 = 0.03;
pub(crate) const PROBE_STEP: f32 = 0.003;
/// How far the tool lifts at most once every skill is done, and how much more at each
/// look that finds it still touching (metres).
pub const RETREAT: f32 = 0.05;
const RETREAT_STEP: f32 = 0.01;
/// A waypoint is a descent's lowest when the next one is this much higher (metres).
const RISE: f32 = 0.002;
/// How far past a slide's last waypoint the guarded slide goes at most, and how much
/// further each step (metres).
pub const MAX_SLIDE: f32 = 0.04;
const SLIDE_STEP: f32 = 0.002;
/// A slide carries the gripped object at one height (within this, metres)...
const SLIDE_LEVEL: f32 = 0.005;
/// ...and moves it at least this far along an axis for it to go on along that one.
const SLIDE_AXIS: f32 = 0.01;
/// The tool has stalled when it moves less than this in a step (metres), this many steps
/// in a row.
const STALL: f32 = 0.0005;
const STALL_STEPS: usize = 3;

/// A trajectory being run: its waypoints (world actions), the one held now and for how
/// many steps, and the most steps one is held.
pub(crate) struct Trajectory {
    waypoints: Vec<Action>,
    hold: usize,
    at: usize,
    held: usize,
    /// How far below the waypoint held the guarded approach has gone.
    probe: f32,
    /// A [`retreat`](Self::retreat) (the tool waiting clear once every skill is done): how
    /// far the retreats have lifted it.
    lifted: Option<f32>,
    /// The guarded slide: the slide's last waypoint and the way it goes on
    /// ([`Slide::find`]), how far past it the slide has gone, and whether it is over.
    slide: Option<Slide>,
}

/// A slide's end, run as a guarded move: where a trajectory slides the gripped object
/// along the floor and lets it go, the tool goes on the way the slide went until it
/// stalls (the object against what it was pushed to), and the rest of the trajectory is
/// run from there. A learnt slide stops a centimetre or three short of the walls the
/// demonstrations pushed the object to; from one look the policy cannot see that, the
/// stalled tool can.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Slide {
    /// The slide's last waypoint (the next lets go).
    end: usize,
    /// Horizontal unit direction to go on in: toward each wall the slide moved toward.
    direction: [f32; 2],
    slid: f32,
    last: Option<[f32; 3]>,
    still: usize,
    over: bool,
}

impl Slide {
    /// The first suction release of `waypoints` that ends a slide: the gripped object
    /// carried at one height by at least [`SLIDE_AXIS`] along an axis.
    fn find(waypoints: &[Action]) -> Option<Slide> {
        let end = (0..waypoints.len().saturating_sub(1))
            .find(|&k| waypoints[k].suction > 0 && waypoints[k + 1].suction <= 0)?;
        let level = |j: usize| {
            waypoints[j].suction > 0
                && (waypoints[j].target.pos[2] - waypoints[end].target.pos[2]).abs() < SLIDE_LEVEL
        };
        let mut start = end;
        while start > 0 && level(start - 1) {
            start -= 1;
        }
        let (a, b) = (waypoints[start].target.pos, waypoints[end].target.pos);
        let axis = |i: usize| {
            let d = b[i] - a[i];
            if d.abs() >= SLIDE_AXIS {
                d.signum()
            } else {
                0.0
            }
        };
        let (x, y) = (axis(0), axis(1));
        let n = (x * x + y * y).sqrt();
        (n > 0.0).then_some(Slide {
            end,
            direction: [x / n, y / n],
            slid: 0.0,
            last: None,
            still: 0,
            over: false,
        })
    }
}

impl Trajectory {
    pub fn new(waypoints: Vec<Action>, hold: usize) -> Trajectory {
        Trajectory {
            waypoints,
            hold: hold.max(1),
            at: 0,
            held: 0,
            probe: 0.0,
            lifted: None,
            slide: None,
        }
    }

    /// A skill's trajectory: [`new`](Self::new), with its slide's end (if any) run as a
    /// guarded move.
    pub fn of_skill(waypoints: Vec<Action>, hold: usize) -> Trajectory {
        let slide = Slide::find(&waypoints);
        Trajectory {
            slide,
            ..Trajectory::new(waypoints, hold)
        }
    }

    /// The guarded slide's action at waypoint `w` (the slide's end) with the tool at
    /// `tool`, or `None` once the slide is over (the rest of the trajectory then moved to
    /// where the tool stalled).
    fn slide_on(&mut self, w: Action, tool: &ToolView) -> Option<Action> {
        let reached = geom::reached(&tool.pose, &w.target, REACHED_POSITION, REACHED_ROTATION);
        let slide = self.slide.as_mut().expect("sliding");
        let pos = tool.pose.pos;
        if slide.slid > 0.0 {
            let moved = slide
                .last
                .map_or(f32::MAX, |p| geom::norm(geom::sub(pos, p)));
            slide.still = if moved < STALL { slide.still + 1 } else { 0 };
        }
        slide.last = Some(pos);
        if slide.still >= STALL_STEPS || slide.slid >= MAX_SLIDE {
            slide.over = true;
            let shift = [pos[0] - w.target.pos[0], pos[1] - w.target.pos[1]];
            for later in &mut self.waypoints[self.at + 1..] {
                later.target.pos[0] += shift[0];
                later.target.pos[1] += shift[1];
            }
            return None;
        }
        if reached || slide.slid > 0.0 || self.held >= self.hold {
            slide.slid += SLIDE_STEP;
        }
        self.held += 1;
        let mut sliding = w;
        sliding.target.pos[0] += slide.direction[0] * slide.slid;
        sliding.target.pos[1] += slide.direction[1] * slide.slid;
        Some(sliding)
    }

    /// Nothing left to do: the cup off, the tool waits where it is for `steps` steps, and
    /// while it still touches what it let go, each retreat lifts it [`RETREAT_STEP`] more
    /// (at most [`RETREAT`] in all). Lifting any further than that would carry the tool out
    /// of where the demonstrations ended, and the progress it reads with it (ProGSS then runs
    /// the last skill again and it touches the object once more).
    pub fn retreat(previous: Option<&Trajectory>, tool: &ToolView, steps: usize) -> Trajectory {
        let (mut clear, mut lifted) = match previous.and_then(|t| Some((t, t.lifted?))) {
            Some((t, lifted)) => (*t.last().expect("a retreat has a waypoint"), lifted),
            None => (
                Action {
                    target: tool.pose,
                    suction: -1,
                },
                0.0,
            ),
        };
        // (A sum of float steps: the margin lets the last whole step count.)
        if tool.in_contact && lifted + RETREAT_STEP <= RETREAT + 1e-4 {
            clear.target.pos[2] += RETREAT_STEP;
            lifted += RETREAT_STEP;
        }
        Trajectory {
            lifted: Some(lifted),
            ..Trajectory::new(vec![clear; steps.max(1)], 1)
        }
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
            let sliding = self
                .slide
                .is_some_and(|s| s.end == self.at && !s.over && tool.attached);
            if sliding {
                match self.slide_on(w, tool) {
                    Some(a) => return Some(a),
                    None => {
                        self.at += 1;
                        self.held = 0;
                        continue;
                    }
                }
            }
            if descent_bottom(&self.waypoints, self.at) && !tool.attached && self.probe < MAX_PROBE
            {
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

/// Whether row `k` of `path` is the lowest of a suction descent: the suction on, the row
/// before higher, and the path after it rising [`RISE`] above it before it goes any lower.
/// A learnt descent's bottom is rounded: the rows just after it may rise by a millimetre at
/// a time, so the next one alone cannot tell. (An open-loop trajectory's waypoints, and a
/// closed-loop chunk's steps: [`super::approach`].)
pub(crate) fn descent_bottom(path: &[Action], k: usize) -> bool {
    let z = |k: usize| path[k].target.pos[2];
    if path[k].suction <= 0 || (k > 0 && z(k - 1) <= z(k)) {
        return false;
    }
    for j in k + 1..path.len() {
        if z(j) < z(k) {
            return false;
        }
        if z(j) > z(k) + RISE {
            return true;
        }
    }
    false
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
        let path: Vec<Action> = zs.iter().map(|&z| point(z)).collect();
        let bottoms: Vec<usize> = (0..zs.len())
            .filter(|&k| descent_bottom(&path, k))
            .collect();
        assert_eq!(bottoms, vec![2]);
        // A path that only goes down, or stops at its lowest, has no bottom to probe from.
        let down = [0.1, 0.09, 0.08].map(point);
        assert!((0..3).all(|k| !descent_bottom(&down, k)));
    }

    #[test]
    fn a_slide_goes_on_until_the_tool_stalls_and_the_rest_is_run_from_there() {
        let point = |x: f32, y: f32, z: f32, suction: i8| Action {
            target: Pose::at([x, y, z]),
            suction,
        };
        // Down onto the object, slide 4 cm in +x (and 3 mm in y: too little to go on in),
        // let go, lift.
        let waypoints = vec![
            point(0.0, 0.0, 0.10, 1),
            point(0.0, 0.0, 0.07, 1),
            point(0.02, 0.001, 0.07, 1),
            point(0.04, 0.003, 0.07, 1),
            point(0.04, 0.003, 0.07, -1),
            point(0.04, 0.003, 0.12, -1),
        ];
        let slide = Slide::find(&waypoints).unwrap();
        assert_eq!(slide.end, 3);
        assert_eq!(slide.direction, [1.0, 0.0]);
        let mut t = Trajectory::of_skill(waypoints, 10);
        // The tool goes where it is sent, but a wall stops the object (and the tool holding
        // it) at x = 5.5 cm.
        let wall = 0.055;
        let mut at = [0.0, 0.0, 0.10];
        let mut gripped = true;
        let mut run = Vec::new();
        while let Some(a) = t.action(&tool(at, gripped)) {
            at = a.target.pos;
            at[0] = at[0].min(wall);
            gripped &= a.suction > 0;
            run.push(a);
            assert!(run.len() < 200, "the trajectory ends");
        }
        // It went on past the slide's last waypoint, held, to the wall...
        let pushed = run
            .iter()
            .filter(|a| a.suction > 0)
            .map(|a| a.target.pos[0]);
        assert!(pushed.fold(0.0, f32::max) > wall);
        // ...let go where the tool stalled, and lifted from there.
        let release = run.iter().find(|a| a.suction < 0).unwrap();
        assert!((release.target.pos[0] - wall).abs() < 1e-6, "{release:?}");
        let lift = run.last().unwrap();
        assert!((lift.target.pos[0] - wall).abs() < 1e-6 && lift.target.pos[2] > 0.1);
        // A descent with no level carry before its release has no slide.
        let place = vec![
            point(0.0, 0.0, 0.20, 1),
            point(0.0, 0.0, 0.10, 1),
            point(0.0, 0.0, 0.10, -1),
        ];
        assert!(Slide::find(&place).is_none());
    }
}
