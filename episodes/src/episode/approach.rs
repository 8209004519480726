//! A closed-loop chunk's suction approach run as a guarded move, as the open-loop
//! trajectory's is ([`super::trajectory`]) and as a robot's suction grasp is: at the lowest
//! step of a descent with the suction on and nothing gripped, the tool goes on down (at
//! most [`MAX_PROBE`], [`PROBE_STEP`] a step) until the cup grips, and the chunk's clock
//! waits meanwhile, so that what follows the grasp in the chunk (the lift, the turn) runs
//! after the grip rather than on the demonstrations' average time.
//!
//! Why: a chunk times the touch as the demonstrations did on average. Inferred every 10
//! steps that hardly matters (the next look sees the miss); at the paper's protocol, a
//! chunk every 50 steps, a learnt flip went down, switched the suction on and lifted before
//! the cup had touched, and did so again at every look (`docs/experiments.md`, "The
//! closed loop and ProGSS"). The cup's vacuum tells the controller what the chunk cannot.

use skill_api::{Action, ToolView};

use super::ensemble::ChunkBuffer;
use super::trajectory::{MAX_PROBE, PROBE_STEP, descent_bottom};

/// The clock of the chunk being run and the guarded approach's state.
#[derive(Debug, Default)]
pub(crate) struct GuardedChunks {
    /// Control steps the chunk's clock has waited for a grip since the chunk came.
    waited: u64,
    /// How far below the descent's lowest step the tool has been sent.
    probe: f32,
}

impl GuardedChunks {
    /// A new chunk has come: its clock starts at its first step.
    pub fn restart(&mut self) {
        *self = GuardedChunks::default();
    }

    /// The action for control step `step` with the tool at `tool`: the chunks' action for
    /// the chunk's own clock, sent further down while a suction descent has not gripped.
    /// `None` when no chunk reaches the step.
    pub fn action(
        &mut self,
        chunks: &mut ChunkBuffer,
        step: u64,
        tool: &ToolView,
    ) -> Option<Action> {
        // `waited` only grows while the chunk's clock is held, so the chunk's step is
        // never ahead of the cell's.
        let at = step - self.waited;
        let bottom = chunks
            .newest(at)
            .is_some_and(|(rows, k)| descent_bottom(rows, k));
        let mut action = chunks.action(at)?;
        if tool.attached {
            self.probe = 0.0;
        } else if action.suction > 0
            // (half a step short: ten steps of 3 mm reach 3 cm, give or take a rounding)
            && self.probe < MAX_PROBE - PROBE_STEP / 2.0
            && (bottom || self.probe > 0.0)
        {
            self.probe += PROBE_STEP;
            self.waited += 1;
            action.target.pos[2] -= self.probe;
        }
        Some(action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skill_api::{Pose, ToolView};

    fn row(z: f32, suction: i8) -> Action {
        Action {
            target: Pose::at([0.0, 0.0, z]),
            suction,
        }
    }

    fn tool(z: f32, attached: bool) -> ToolView {
        ToolView {
            pose: Pose::at([0.0, 0.0, z]),
            suction_on: true,
            attached,
            in_contact: attached,
            cup_radius: 0.02,
        }
    }

    /// The height `g` sends the tool to at `step`, the tool at `tool`.
    fn z(g: &mut GuardedChunks, chunks: &mut ChunkBuffer, step: u64, tool: &ToolView) -> f32 {
        g.action(chunks, step, tool).unwrap().target.pos[2]
    }

    /// Down to 0.10 with the suction on, then up: the lift is the grasp's.
    fn descent() -> Vec<Action> {
        [0.2, 0.15, 0.1, 0.15, 0.2].map(|z| row(z, 1)).to_vec()
    }

    #[test]
    fn a_descent_that_has_not_gripped_goes_on_down_and_the_chunk_waits() {
        let mut chunks = ChunkBuffer::new(None);
        chunks.push(0, 0, descent());
        let mut g = GuardedChunks::default();
        assert_eq!(z(&mut g, &mut chunks, 0, &tool(0.1, false)), 0.2);
        assert_eq!(z(&mut g, &mut chunks, 1, &tool(0.1, false)), 0.15);
        // The bottom, not gripped: 3 mm further each step, the lift held back.
        assert!((z(&mut g, &mut chunks, 2, &tool(0.1, false)) - 0.097).abs() < 1e-6);
        assert!((z(&mut g, &mut chunks, 3, &tool(0.1, false)) - 0.094).abs() < 1e-6);
        // Gripped: the chunk goes on from its bottom step, then lifts.
        assert_eq!(z(&mut g, &mut chunks, 4, &tool(0.1, true)), 0.1);
        assert_eq!(z(&mut g, &mut chunks, 5, &tool(0.1, true)), 0.15);
        assert_eq!(z(&mut g, &mut chunks, 6, &tool(0.1, true)), 0.2);
        // A new chunk runs on its own clock.
        g.restart();
        chunks.push(7, 0, descent());
        assert_eq!(z(&mut g, &mut chunks, 7, &tool(0.1, true)), 0.2);
    }

    #[test]
    fn the_probe_gives_up_at_its_depth_and_a_gripped_or_suction_off_descent_is_run_as_given() {
        let mut chunks = ChunkBuffer::new(None);
        let mut long = descent();
        long.extend([0.2; 20].map(|z| row(z, 1)));
        chunks.push(0, 0, long);
        let mut g = GuardedChunks::default();
        let zs: Vec<f32> = (0..20)
            .map(|s| z(&mut g, &mut chunks, s, &tool(0.2, false)))
            .collect();
        let lowest = zs.iter().cloned().fold(f32::INFINITY, f32::min);
        assert!((lowest - (0.1 - MAX_PROBE)).abs() < 1e-4, "{zs:?}");
        // After the probe's depth the chunk goes on: the lift comes.
        assert!(zs.iter().rposition(|&z| z < 0.1).unwrap() < 13, "{zs:?}");
        assert_eq!(zs[13], 0.15);
        // Suction off, or the object already held: the chunk as given.
        for (suction, attached) in [(-1, false), (1, true)] {
            let mut chunks = ChunkBuffer::new(None);
            chunks.push(
                0,
                0,
                [0.2, 0.15, 0.1, 0.15].map(|z| row(z, suction)).to_vec(),
            );
            let mut g = GuardedChunks::default();
            let zs: Vec<f32> = (0..4)
                .map(|s| z(&mut g, &mut chunks, s, &tool(0.1, attached)))
                .collect();
            assert_eq!(zs, vec![0.2, 0.15, 0.1, 0.15]);
        }
    }
}
