//! An episode of a task demonstrated in several sequences: the start region drawn for it,
//! where the object is put there, and the orderings that may run from it.

use skill_api::{CellGeometry, Corner, ObjectSpec, SceneSpec};

use crate::plugins::{PluginFault, SkillHandle};
use crate::task::{Placement, Start, StartDraw, Task};

/// The start region of one episode and the orderings demonstrated from it.
#[derive(Clone, Debug, PartialEq)]
pub struct RegionStart {
    pub region: String,
    pub place: Placement,
    /// Orderings of the task's skills (positions) demonstrated from the region.
    pub sequences: Vec<Vec<usize>>,
    /// Index into `sequences` of the one an expert runs (drawn from the episode's seed).
    pub drawn: usize,
}

impl RegionStart {
    /// The start of the episode of `seed` of `task`: none for a task of one sequence.
    pub fn draw(task: &Task, seed: u64) -> Option<RegionStart> {
        let d = StartDraw::of(&task.starts, seed)?;
        let Start {
            region,
            place,
            sequences,
        } = task.starts[d.start].clone();
        Some(RegionStart {
            region,
            place,
            sequences,
            drawn: d.sequence,
        })
    }

    /// The ordering an expert runs.
    pub fn expert_order(&self) -> &[usize] {
        &self.sequences[self.drawn]
    }

    /// The episode's first scene: the standing object, or the named skill's sampler's.
    pub fn scene(
        &self,
        skills: &mut [SkillHandle],
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> Result<SceneSpec, PluginFault> {
        match self.place {
            Placement::Standing { range } => {
                Ok(crate::task::standing_scene(seed, object, cell, goal, range))
            }
            Placement::Sampler(k) => skills[k].sample_scene(seed, object, cell, goal),
        }
    }
}
