//! How an episode is scored, whoever acts in it (the experts or a model): one rule, so an
//! expert's report and a model's count the same things.
//!
//! Skills are scored in sequence order (for a task of several sequences, the order of the
//! one that runs). The running skill's segments count as they pass their tests. A skill is
//! done when its success test holds, or when a later skill's test holds first (the task
//! went on past it: a learned policy may hand a flipped object on to `pick` before it is
//! set down); its strict `own_test` is then false. The task is complete when every skill
//! is done and the finishing tests (the last skill's, or the task's `finish`) then hold
//! together for the hold window.

use skill_api::CellView;

use super::record::Outcome;
use crate::plugins::{PluginFault, SkillHandle};

#[derive(Clone, Debug)]
pub(super) struct Scorer {
    /// Positions (into the task's skills) in the order they are scored; `None`: as listed.
    order: Option<Vec<usize>>,
    /// Index into the order of the first skill not yet done (the skills' count once all
    /// are).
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
            order: None,
            stage,
            stage_start: step,
            held: 0,
        }
    }

    /// Scoring a whole episode whose skills run in `order` (positions into the task's
    /// skills).
    pub fn ordered(order: Vec<usize>, step: u64) -> Scorer {
        Scorer {
            order: Some(order),
            ..Scorer::from_stage(0, step)
        }
    }

    /// Score in `order` from now on (before any skill is done: a model's episode of a task
    /// of several sequences, once ProGSS has chosen one).
    pub fn set_order(&mut self, order: Vec<usize>) {
        debug_assert_eq!(self.stage, 0, "the order is settled once a skill is done");
        self.order = Some(order);
    }

    /// Index into the order of the first skill not yet done.
    pub fn stage(&self) -> usize {
        self.stage
    }

    /// The position (into the task's skills) of the skill at `stage` of the order.
    pub fn position(&self, stage: usize) -> usize {
        self.order.as_ref().map_or(stage, |o| o[stage])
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
        for st in self.stage.min(n)..n {
            skills[self.position(st)].prefetch_tests(view);
        }
        while self.stage < n {
            let stage = self.stage;
            let at = self.position(stage);
            for (j, done) in out.skills[at].segments.iter_mut().enumerate() {
                *done |= skills[at].segment_success(view, j as u32)?;
            }
            // This skill's test, or else the furthest later one's.
            let mut reached = None;
            for st in std::iter::once(stage).chain((stage + 1..n).rev()) {
                if skills[self.position(st)].success(view)? {
                    reached = Some(st);
                    break;
                }
            }
            let Some(last) = reached else { break };
            for st in stage..last {
                let passed = &mut out.skills[self.position(st)];
                passed.completed = true;
                passed.segments.iter_mut().for_each(|d| *d = true);
            }
            let s = &mut out.skills[self.position(last)];
            s.completed = true;
            s.own_test = true;
            s.segments.iter_mut().for_each(|d| *d = true);
            s.steps = view.step - self.stage_start;
            self.stage_start = view.step;
            self.stage = last + 1;
        }
        Ok(self.stage)
    }

    /// Whether the last skill's test holding now would complete the hold window.
    pub fn completes_on_success(&self, hold_steps: u64) -> bool {
        self.held + 1 >= hold_steps
    }

    /// Once every skill is done: whether the finishing tests (of `finish`, positions into
    /// `skills`) have now held together for `hold_steps` steps in a row, which completes
    /// the task.
    pub fn hold(
        &mut self,
        view: &CellView,
        skills: &mut [SkillHandle],
        finish: &[usize],
        hold_steps: u64,
        out: &mut Outcome,
    ) -> Result<bool, PluginFault> {
        let mut holds = true;
        for &k in finish {
            holds = holds && skills[k].success(view)?;
        }
        if holds {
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

    /// Positions of the tests that finish the task: `finish` where the task names them,
    /// else the last skill of the order.
    pub fn finishing(&self, finish: &[usize], n: usize) -> Vec<usize> {
        if finish.is_empty() {
            vec![self.position(n - 1)]
        } else {
            finish.to_vec()
        }
    }
}
