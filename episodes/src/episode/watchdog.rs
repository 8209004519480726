//! The closed loop's stall watchdog: where the task's progress (ρ summed over the sequence)
//! has not risen for [`LoopSetup::rewind_after`](super::LoopSetup) steps while a skill is
//! chosen and the tool is held at the workspace's limits, the tool goes back, suction off
//! and clear of the totes' walls, to where that skill was taken over, and the model looks
//! again from there.
//!
//! Why: a learned skill that leaves the states its demonstrations visited rarely finds its
//! way back. Of the 30 held-out disturbed episodes the shipped MuST failed, 29 had the tool
//! driven to the workspace's limits (along a tote's floor, or outside the totes to the edge
//! of the workspace) with ρ standing still, for the thousands of steps left; 6 of the 290
//! it completed ever stood so. ρ is what tells the robot it is stuck (a single-head model
//! has none, and no watchdog), the limits that it is lost rather than slow (a redo's ρ may
//! read high from its first look and rise only at its end), and the pose it took the skill
//! over at is one its demonstrations began from.

use skill_api::{Action, Pose, ToolView};

use super::model_policy::Inference;
use super::trajectory::Trajectory;

/// ρ summed over the sequence must rise this much within the window (a look's ρ wavers by
/// a hundredth or so while nothing happens).
const RISE: f32 = 0.02;
/// The rewind carries the tool at least this high between the two poses (metres): above
/// both totes' walls (18 cm), as the experts cross between them.
const CLEAR_HEIGHT: f32 = 0.25;
/// The tool is held at the workspace's limits within this (metres).
const AT_LIMIT: f32 = 0.005;
/// The most steps the rewind holds each of its waypoints (it moves on once reached).
const WAYPOINT_HOLD: usize = 150;

/// The watchdog of one episode.
#[derive(Debug, Default)]
pub(crate) struct Watchdog {
    /// The window's looks: control step and ρ summed.
    window: Vec<(u64, f32)>,
    /// Per sequence position: where the tool was when that skill was taken over (the first
    /// time, or again after a later skill of the sequence had run).
    entries: Vec<Option<Pose>>,
    /// The furthest sequence position chosen so far.
    furthest: Option<usize>,
    /// The last position chosen.
    last: Option<usize>,
}

impl Watchdog {
    /// Read one closed-loop look (`inference`, with the tool at `tool`): the rewind to run
    /// now when ρ has not risen for `after` steps, else `None`.
    pub fn look(
        &mut self,
        inference: &Inference,
        sequence: &[String],
        tool: &ToolView,
        after: u64,
    ) -> Option<Trajectory> {
        let chosen = inference
            .chosen
            .as_ref()
            .and_then(|c| sequence.iter().position(|s| s == c));
        let Some(k) = chosen else {
            // Every skill done (or no selector): the tool waits clear, nothing to redo.
            self.window.clear();
            self.last = None;
            return None;
        };
        if self.entries.len() < sequence.len() {
            self.entries.resize(sequence.len(), None);
        }
        // Taken over: for the first time, or again once a later skill has run (a redo).
        let redo = self.furthest.is_some_and(|f| f > k) && self.last != Some(k);
        if self.entries[k].is_none() || redo {
            self.entries[k] = Some(tool.pose);
        }
        self.furthest = Some(self.furthest.map_or(k, |f| f.max(k)));
        self.last = Some(k);
        let step = inference.step;
        let total: f32 = inference.progress.iter().sum();
        self.window.push((step, total));
        // The look `after` steps back is the window's first; ρ since then must have risen.
        let start = self.window.iter().rposition(|&(s, _)| s + after <= step)?;
        self.window.drain(..start);
        let base = self.window[0].1;
        let best = self.window[1..]
            .iter()
            .map(|&(_, p)| p)
            .fold(f32::NEG_INFINITY, f32::max);
        // Stalled but still where demonstrations go: slow is not stuck (a redo's ρ may
        // read high from its first look, and rise only at its end).
        if best - base >= RISE || !cell::at_workspace_edge(tool.pose.pos, AT_LIMIT) {
            return None;
        }
        self.window.clear();
        self.last = None;
        let entry = self.entries[k].expect("recorded above");
        Some(rewind(&tool.pose, &entry))
    }
}

/// The tool from `from` back to `to`, suction off: straight up to clear the walls, across,
/// and down.
fn rewind(from: &Pose, to: &Pose) -> Trajectory {
    let high = from.pos[2].max(to.pos[2]).max(CLEAR_HEIGHT);
    let at = |pose: &Pose, z: f32| {
        let mut target = *pose;
        target.pos[2] = z;
        Action {
            target,
            suction: -1,
        }
    };
    Trajectory::new(
        vec![at(from, high), at(to, high), at(to, to.pos[2])],
        WAYPOINT_HOLD,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn look(step: u64, chosen: Option<&str>, progress: [f32; 2]) -> Inference {
        Inference {
            step,
            chosen: chosen.map(str::to_string),
            segment: None,
            progress: progress.to_vec(),
            tool: [0.0; 3],
            target: [0.0; 3],
            suction: 1,
        }
    }

    fn tool(x: f32) -> ToolView {
        ToolView {
            pose: Pose::at([x, 0.0, 0.1]),
            suction_on: true,
            attached: false,
            in_contact: false,
            cup_radius: 0.02,
        }
    }

    fn seq() -> Vec<String> {
        vec!["a".into(), "b".into()]
    }

    #[test]
    fn progress_that_rises_never_rewinds() {
        let mut w = Watchdog::default();
        for s in 0..100 {
            let rho = (s as f32 * 0.01).min(1.0);
            assert!(
                w.look(
                    &look(s * 10, Some("a"), [rho, 0.0]),
                    &seq(),
                    &tool(0.0),
                    300
                )
                .is_none()
            );
        }
    }

    #[test]
    fn a_stall_at_the_workspace_limits_rewinds_to_where_the_skill_was_taken_over() {
        let mut w = Watchdog::default();
        // `a` done, `b` taken over at x = 0.3, then nothing rises.
        w.look(&look(0, Some("a"), [0.5, 0.0]), &seq(), &tool(0.0), 300);
        w.look(&look(10, Some("b"), [1.0, 0.0]), &seq(), &tool(0.3), 300);
        // Stalled where demonstrations go: slow, not stuck.
        for s in 2..60u64 {
            let r = w.look(
                &look(s * 10, Some("b"), [1.0, 0.4]),
                &seq(),
                &tool(0.5),
                300,
            );
            assert!(r.is_none());
        }
        // At the workspace's edge: stuck.
        let mut fired = None;
        for s in 60..100u64 {
            let r = w.look(
                &look(s * 10, Some("b"), [1.0, 0.4]),
                &seq(),
                &tool(0.65),
                300,
            );
            if let Some(t) = r {
                fired = Some((s * 10, t));
                break;
            }
        }
        let (at, mut t) = fired.expect("a stall of 300 steps rewinds");
        // ρ last rose at step 20: the first look at the edge rewinds.
        assert_eq!(at, 600);
        // Up from where the tool stands, across, down to the hand-over pose, suction off.
        let mut end = None;
        let mut tool_now = tool(0.65);
        while let Some(a) = t.action(&tool_now) {
            assert_eq!(a.suction, -1);
            tool_now.pose = a.target;
            end = Some(a.target.pos);
        }
        let end = end.unwrap();
        assert!(
            (end[0] - 0.3).abs() < 1e-6 && (end[2] - 0.1).abs() < 1e-6,
            "{end:?}"
        );
        // Every skill done: the watchdog waits, however long the hold.
        for s in 100..200u64 {
            assert!(
                w.look(&look(s * 10, None, [1.0, 1.0]), &seq(), &tool(0.65), 300)
                    .is_none()
            );
        }
    }
}
