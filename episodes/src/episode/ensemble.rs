//! Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023): when a model
//! infers more often than its chunk is long, several chunks predict the same control step;
//! the action run is their weighted mean, which smooths the jitter between inferences that a
//! precise skill (pushing into a corner within 2 cm) cannot afford. Without ensembling only
//! the newest chunk is kept, which is plain receding-horizon execution.

use std::collections::VecDeque;

use skill_api::geom::Quat;
use skill_api::{Action, Pose};

/// One chunk, predicted at control step `start` by head `head`.
struct Chunk {
    start: u64,
    head: usize,
    actions: Vec<Action>,
}

/// The live chunks of an episode.
pub struct ChunkBuffer {
    /// Weight of a prediction made `age` steps ago: `exp(-decay · age)`; `None` keeps only the
    /// newest chunk.
    decay: Option<f32>,
    chunks: VecDeque<Chunk>,
}

impl ChunkBuffer {
    pub fn new(decay: Option<f32>) -> ChunkBuffer {
        ChunkBuffer {
            decay,
            chunks: VecDeque::new(),
        }
    }

    /// Drop every chunk (the tool is taken elsewhere: none of them applies any more).
    pub fn clear(&mut self) {
        self.chunks.clear();
    }

    /// Add a chunk predicted at `start`. A chunk from another head (ProGSS moved on to a new
    /// skill) replaces the older ones: a skill's motion is not averaged with the last one's.
    pub fn push(&mut self, start: u64, head: usize, actions: Vec<Action>) {
        if self.decay.is_none() || self.chunks.back().is_some_and(|c| c.head != head) {
            self.chunks.clear();
        }
        self.chunks.push_back(Chunk {
            start,
            head,
            actions,
        });
    }

    /// The newest chunk's actions and the row of them for control step `step`, if it
    /// reaches that step.
    pub fn newest(&self, step: u64) -> Option<(&[Action], usize)> {
        let c = self.chunks.back()?;
        let row = step.checked_sub(c.start)? as usize;
        (row < c.actions.len()).then_some((&c.actions[..], row))
    }

    /// The action for control step `step`, or `None` when no chunk reaches it.
    pub fn action(&mut self, step: u64) -> Option<Action> {
        self.chunks
            .retain(|c| c.start <= step && ((step - c.start) as usize) < c.actions.len());
        let decay = self.decay.unwrap_or(0.0);
        let newest = self.chunks.back()?;
        let reference = Quat(newest.actions[(step - newest.start) as usize].target.rot);
        let (mut w_sum, mut pos, mut rot, mut suction) = (0f32, [0f32; 3], [0f32; 4], 0f32);
        for c in &self.chunks {
            let age = (step - c.start) as f32;
            let w = (-decay * age).exp();
            let a = &c.actions[(step - c.start) as usize];
            // q and -q are the same rotation: add each on the reference's side.
            let q = a.target.rot;
            let side = if reference.0.iter().zip(&q).map(|(a, b)| a * b).sum::<f32>() < 0.0 {
                -1.0
            } else {
                1.0
            };
            for (p, t) in pos.iter_mut().zip(a.target.pos) {
                *p += w * t;
            }
            for (r, q) in rot.iter_mut().zip(q) {
                *r += w * side * q;
            }
            suction += w * a.suction as f32;
            w_sum += w;
        }
        Some(Action {
            target: Pose {
                pos: pos.map(|p| p / w_sum),
                rot: Quat(rot).normalized().0,
            },
            suction: if suction > 0.0 { 1 } else { -1 },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(x: f32, len: usize, suction: i8) -> Vec<Action> {
        (0..len)
            .map(|_| Action {
                target: Pose::at([x, 0.0, 0.0]),
                suction,
            })
            .collect()
    }

    #[test]
    fn without_ensembling_the_newest_chunk_runs_alone() {
        let mut b = ChunkBuffer::new(None);
        b.push(0, 0, chunk(1.0, 10, 1));
        b.push(5, 0, chunk(3.0, 10, -1));
        let a = b.action(6).unwrap();
        assert_eq!(a.target.pos[0], 3.0);
        assert_eq!(a.suction, -1);
        assert!(b.action(15).is_none());
    }

    #[test]
    fn overlapping_chunks_are_averaged_until_the_head_changes() {
        let mut b = ChunkBuffer::new(Some(0.0));
        b.push(0, 0, chunk(1.0, 10, 1));
        b.push(5, 0, chunk(3.0, 10, 1));
        assert!((b.action(6).unwrap().target.pos[0] - 2.0).abs() < 1e-6);
        // The first chunk has run out by step 10.
        assert!((b.action(10).unwrap().target.pos[0] - 3.0).abs() < 1e-6);
        b.push(11, 1, chunk(7.0, 10, -1));
        let a = b.action(11).unwrap();
        assert_eq!(a.target.pos[0], 7.0);
        assert_eq!(a.suction, -1);
    }
}
