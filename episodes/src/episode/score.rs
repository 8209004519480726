//! How an episode is scored, whoever acts in it (the experts or a model): one rule, so an
//! expert's report and a model's count the same things.
//!
//! Skills are scored in sequence order. The running skill's segments count as they pass
//! their tests. A skill is done when its success test holds, or when a later skill's test
//! holds first (the task went on past it: a learned policy may hand a flipped object on to
//! `pick` before it is set down); its strict `own_test` is then false. The task is complete
//! when every skill is done and the last one's test then holds for the hold window.

use skill_api::CellView;

use super::record::Outcome;
use crate::plugins::{PluginFault, SkillHandle};

#[derive(Clone, Debug)]
pub(super) struct Scorer {
    /// The first skill not yet done (the sequence's length once all are).
    stage: usize,
    /// The step at which the previous skill was done.
    stage_start: u64,
    /// Steps in a row the last skill's test has held, once all are done.
    held: u64,
}

impl Scorer {
    /// Scoring from the skill at `stage` on (0 for a whole episode).
    pub fn from_stage(stage: usize, step: u64) -> Scorer {
        Scorer {
            stage,
            stage_start: step,
            held: 0,
        }
    }

    pub fn stage(&self) -> usize {
        self.stage
    }

    /// Score again from the skill at `stage` on, as of `step`: the world undid it (an
    /// `eval --disturb` disturbance). The skills' entries keep what they reached before.
    pub fn rewind(&mut self, stage: usize, step: u64) {
        if stage < self.stage {
            self.stage = stage;
            self.stage_start = step;
        }
        self.held = 0;
    }

    /// Score the cell as it is now, advancing past every skill that is done.
    pub fn update(
        &mut self,
        view: &CellView,
        skills: &mut [SkillHandle],
        out: &mut Outcome,
    ) -> Result<usize, PluginFault> {
        let n = skills.len();
        // Every test this may read, asked at once (isolated skills answer in parallel).
        for skill in &mut skills[self.stage.min(n)..] {
            skill.prefetch_tests(view);
        }
        while self.stage < n {
            let stage = self.stage;
            for (j, done) in out.skills[stage].segments.iter_mut().enumerate() {
                *done |= skills[stage].segment_success(view, j as u32)?;
            }
            // This skill's test, or else the furthest later one's.
            let mut reached = None;
            for k in std::iter::once(stage).chain((stage + 1..n).rev()) {
                if skills[k].success(view)? {
                    reached = Some(k);
                    break;
                }
            }
            let Some(k) = reached else { break };
            for passed in &mut out.skills[stage..k] {
                passed.completed = true;
                passed.segments.iter_mut().for_each(|d| *d = true);
            }
            let s = &mut out.skills[k];
            s.completed = true;
            s.own_test = true;
            s.segments.iter_mut().for_each(|d| *d = true);
            s.steps = view.step - self.stage_start;
            self.stage_start = view.step;
            self.stage = k + 1;
        }
        Ok(self.stage)
    }

    /// Whether the last skill's test holding now would complete the hold window.
    pub fn completes_on_success(&self, hold_steps: u64) -> bool {
        self.held + 1 >= hold_steps
    }

    /// Once every skill is done: whether the last skill's test has now held for
    /// `hold_steps` steps in a row, which completes the task.
    pub fn hold(
        &mut self,
        view: &CellView,
        last: &mut SkillHandle,
        hold_steps: u64,
        out: &mut Outcome,
    ) -> Result<bool, PluginFault> {
        if last.success(view)? {
            self.held += 1;
            if self.held >= hold_steps {
                out.completed = true;
                out.execution_steps = Some(view.step);
                return Ok(true);
            }
        } else {
            self.held = 0;
        }
        Ok(false)
    }
}
