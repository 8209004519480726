//! Disturbances of evaluated episodes (`eval --disturb`), the world changes ProGSS exists
//! for (paper §I, §V-B): a skill that succeeded is undone, or one that was due is done
//! already, and a progress-guided selector should redo or skip it where a single head
//! carries on with its plan.
//!
//! Each episode draws at most one disturbance from its own seed, and its moment and
//! placement from the disturbance's own seed, so a run reproduces and shards. A
//! disturbance waits for its moment: the skill it undoes must have succeeded (and the tool
//! be clear of where the object is put); an episode that never gets there is reported as
//! drawn but not disturbed.

use serde::{Deserialize, Serialize};
use skill_api::geom;
use skill_api::prelude::SplitMix;
use skill_api::{Pose, SceneSpec};

use super::record::Outcome;
use super::runner::EpisodeSpec;
use super::score::Scorer;
use crate::cell::{self, Cell};
use crate::plugins::{Plugin, PluginFault, SkillHandle};

/// What is done to an episode.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum DisturbKind {
    /// After flip has succeeded, the object is put back leaning on a picking-tote wall:
    /// flip must be redone.
    KnockBack,
    /// The episode starts with the object already lying pickable: flip must be skipped.
    PreFlipped,
    /// The cup lets go of the object mid-carry, over the picking tote: pick must be redone.
    Drop,
    /// After push released the packed object, it is shoved a few centimetres out of its
    /// corner: push must be redone.
    Nudge,
}

impl DisturbKind {
    pub const ALL: [DisturbKind; 4] = [
        DisturbKind::KnockBack,
        DisturbKind::PreFlipped,
        DisturbKind::Drop,
        DisturbKind::Nudge,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DisturbKind::KnockBack => "knock-back",
            DisturbKind::PreFlipped => "pre-flipped",
            DisturbKind::Drop => "drop",
            DisturbKind::Nudge => "nudge",
        }
    }

    /// The skill the disturbance calls on.
    pub fn skill(self) -> &'static str {
        match self {
            DisturbKind::KnockBack | DisturbKind::PreFlipped => "flip",
            DisturbKind::Drop => "pick",
            DisturbKind::Nudge => "push",
        }
    }

    /// Whether that skill is to be redone (else skipped).
    pub fn redoes(self) -> bool {
        self != DisturbKind::PreFlipped
    }

    /// The skills a task must have for this disturbance to mean something, in the order
    /// they must come.
    fn needs(self) -> &'static [&'static str] {
        match self {
            DisturbKind::KnockBack => &["flip"],
            DisturbKind::PreFlipped => &["flip", "pick"],
            DisturbKind::Drop => &["pick", "pack"],
            DisturbKind::Nudge => &["push"],
        }
    }
}

/// `eval --disturb KINDS --disturb-rate R`: each episode is disturbed with chance `rate`,
/// by one of `kinds` drawn uniformly.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Disturbances {
    pub kinds: Vec<DisturbKind>,
    pub rate: f32,
}

/// One episode's disturbance: its kind and the seed of its moment and placement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Disturbance {
    pub kind: DisturbKind,
    pub seed: u64,
}

impl Disturbances {
    /// From `--disturb KINDS --disturb-rate RATE` for the task in `task_file` of
    /// `sequence`: a rate other than the default without kinds is refused (it would
    /// silently do nothing), and so is a kind the task cannot meet ([`check`](Self::check)).
    pub fn of_flags(
        kinds: &[DisturbKind],
        rate: f32,
        sequence: &[&Plugin],
        task: &crate::task::Task,
    ) -> anyhow::Result<Disturbances> {
        let task_file = task.path.as_path();
        if kinds.is_empty() && rate != 1.0 {
            anyhow::bail!("--disturb-rate {rate}: give the kinds to draw with --disturb");
        }
        if let Some(kind) = kinds.first()
            && !task.starts.is_empty()
        {
            anyhow::bail!(
                "--disturb {}: the task in {} is demonstrated in several sequences (`starts`); disturbances run on a task of one sequence",
                kind.name(),
                task_file.display()
            );
        }
        let d = Disturbances {
            kinds: kinds.to_vec(),
            rate,
        };
        let names: Vec<&str> = sequence.iter().map(|p| p.name()).collect();
        d.check(&names, task_file)?;
        Ok(d)
    }

    pub fn is_none(&self) -> bool {
        self.kinds.is_empty() || self.rate == 0.0
    }

    /// The disturbance of the episode of seed `seed`, if it draws one.
    pub fn draw(&self, seed: u64) -> Option<Disturbance> {
        if self.is_none() {
            return None;
        }
        let mut rng = SplitMix::new(seed ^ 0xD157_0B5E_A11C_E5ED);
        if rng.next_f32() >= self.rate {
            return None;
        }
        let kind = self.kinds[rng.index(self.kinds.len())];
        Some(Disturbance {
            kind,
            seed: rng.next_u64(),
        })
    }

    /// Refuse a kind that the task's `sequence` cannot meet, naming it and the task file.
    pub fn check(&self, sequence: &[&str], task_file: &std::path::Path) -> anyhow::Result<()> {
        for &kind in &self.kinds {
            let at: Vec<Option<usize>> = kind
                .needs()
                .iter()
                .map(|s| sequence.iter().position(|q| q == s))
                .collect();
            let ordered = at
                .windows(2)
                .all(|w| matches!(w, [Some(a), Some(b)] if a < b));
            if at.iter().any(Option::is_none) || !ordered {
                anyhow::bail!(
                    "--disturb {}: the task in {} (sequence {}) has no {} for it to call on",
                    kind.name(),
                    task_file.display(),
                    sequence.join(" > "),
                    kind.needs().join(" then ")
                );
            }
        }
        Ok(())
    }
}

/// What was done to an episode, for its report entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Disturbed {
    pub kind: DisturbKind,
    /// The skill it called on (to be redone, or skipped for `pre-flipped`).
    pub skill: String,
    /// The control step it was done at; absent when the episode never reached its moment.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<u64>,
}

/// Largest delay after the moment becomes possible (control steps), so that the world
/// changes at many points of the next skill, not only at the hand-over.
const KNOCK_DELAY: u64 = 60;
/// Tilt below which the object lies as flip leaves it (radians, about 11°).
const KNOCK_FLAT: f32 = 0.2;
const DROP_DELAY: u64 = 12;
/// Largest delay of a nudge after push has let go and the tool is clear (control steps).
/// Counted from that moment, not from the goal held: an expert's tool climbs about 7 mm a
/// step, so this spreads the demonstrated redos over every height a learned retreat stops
/// at (counted in held steps, the experts' tools were all 13 cm or more up, where a learned
/// push idles at 10–13: docs/experiments.md, "Disturbances").
const NUDGE_DELAY: u64 = 30;
/// Steps the suction fails for after a drop: long enough for the object to fall clear.
const DROP_SUCTION_OFF: u64 = 40;
/// The nudge: along one wall's normal out of the corner, along the other, yaw (metres,
/// metres, radians).
const NUDGE_MAIN: (f32, f32) = (0.03, 0.06);
const NUDGE_SIDE: f32 = 0.02;
const NUDGE_YAW: f32 = 0.12;
/// Clearance between the tool and the object's new place (metres, beyond its half size).
const CLEARANCE: f32 = 0.05;

/// One episode's disturbance as it runs.
pub(crate) struct Disturber {
    rng: SplitMix,
    /// Position in the sequence of the skill it calls on.
    target: usize,
    delay: u64,
    /// The step from which its moment was possible (knock-back and drop).
    since: Option<u64>,
    /// Where knock-back puts the object (drawn once, when first needed).
    leaning: Option<Pose>,
    /// A drop's scoring goes back once the object has fallen: at this step.
    rewind_at: Option<u64>,
    /// The skill a nudge calls on has held the object (it may let go before it is scored
    /// done: a learned push that stops short is nudged as the expert's finished one is).
    gripped: bool,
    pub record: Option<Disturbed>,
}

impl Disturber {
    pub fn new(plan: Option<Disturbance>, sequence: &[&Plugin]) -> Disturber {
        let mut rng = SplitMix::new(plan.map_or(0, |p| p.seed));
        let target = plan.map_or(0, |p| {
            sequence
                .iter()
                .position(|s| s.name() == p.kind.skill())
                .expect("eval checks the task has the skills a disturbance calls on")
        });
        let delay = match plan.map(|p| p.kind) {
            Some(DisturbKind::KnockBack) => rng.index(KNOCK_DELAY as usize + 1) as u64,
            Some(DisturbKind::Drop) => rng.index(DROP_DELAY as usize + 1) as u64,
            Some(DisturbKind::Nudge) => rng.index(NUDGE_DELAY as usize + 1) as u64,
            _ => 0,
        };
        Disturber {
            rng,
            target,
            delay,
            since: None,
            leaning: None,
            rewind_at: None,
            gripped: false,
            record: plan.map(|p| Disturbed {
                kind: p.kind,
                skill: p.kind.skill().to_string(),
                step: None,
            }),
        }
    }

    /// The kind still to be done, if any.
    fn pending(&self) -> Option<DisturbKind> {
        let r = self.record.as_ref()?;
        r.step.is_none().then_some(r.kind)
    }

    /// The scene the episode starts in, where the disturbance changes it (`pre-flipped`:
    /// the object lying as pick starts it, the tool where the first skill starts it).
    pub fn start_scene(
        &mut self,
        skills: &mut [SkillHandle],
        sequence: &[&Plugin],
        spec: &EpisodeSpec,
        scene: SceneSpec,
    ) -> Result<SceneSpec, PluginFault> {
        if self.pending() != Some(DisturbKind::PreFlipped) {
            return Ok(scene);
        }
        let pick = sequence
            .iter()
            .position(|s| s.name() == "pick")
            .expect("checked: pre-flipped needs pick");
        let lying = skills[pick].sample_scene(
            self.rng.next_u64(),
            spec.object,
            &cell::geometry(),
            spec.goal,
        )?;
        self.mark(0);
        Ok(SceneSpec {
            object_pose: lying.object_pose,
            ..scene
        })
    }

    fn mark(&mut self, step: u64) {
        if let Some(r) = &mut self.record {
            r.step = Some(step);
        }
    }

    /// Between two steps of a chunk, where the task is scored only up to the last look
    /// (`stage`): a drop, whose moment (a carry over the picking tote) may pass between two
    /// looks and needs nothing scoring has not read. Its scoring goes back at a later
    /// [`poll`](Self::poll). The other kinds wait for the scored state.
    pub fn between_steps(&mut self, cell: &mut Cell, stage: usize) {
        if self.pending() == Some(DisturbKind::Drop) {
            self.poll_drop(cell, stage);
        }
    }

    fn poll_drop(&mut self, cell: &mut Cell, stage: usize) {
        let view = cell.view();
        // Held clear of the walls and still over the picking tote: the carry has begun,
        // whether or not pick's own test has been read as done yet (a learned flip may
        // hand over without its own test holding, so the scored stage may still be flip's;
        // flip never lifts the object that high).
        let tote = &view.geometry.pick_tote;
        let carried = stage <= self.target + 1
            && view.tool.attached
            && geom::lowest_z(&view.object) > tote.center[2] + tote.wall_height
            && tote.contains_xy(view.object.pose.pos, 0.0);
        if !carried {
            return;
        }
        let since = *self.since.get_or_insert(view.step);
        if view.step < since + self.delay {
            return;
        }
        // Scored as undone once it has landed: an expert taking pick up again reads where
        // the object lies, not where it fell from.
        cell.drop_object(DROP_SUCTION_OFF);
        self.rewind_at = Some(view.step + DROP_SUCTION_OFF);
        self.mark(view.step);
    }

    /// Between steps, with the task scored up to the cell's present (`stage`: the first
    /// skill not yet done): disturb the cell
    /// if this is the moment. Returns the stage scoring must go back to when it did.
    pub fn poll(
        &mut self,
        cell: &mut Cell,
        skills: &mut [SkillHandle],
        spec: &EpisodeSpec,
        stage: usize,
    ) -> Result<Option<usize>, PluginFault> {
        let step = cell.steps();
        if let Some(at) = self.rewind_at
            && step >= at
        {
            self.rewind_at = None;
            return Ok(Some(self.target));
        }
        let Some(kind) = self.pending() else {
            return Ok(None);
        };
        if kind == DisturbKind::Drop {
            self.poll_drop(cell, stage);
            return Ok(None);
        }
        let view = cell.view();
        let possible = match kind {
            DisturbKind::PreFlipped | DisturbKind::Drop => false,
            // Flip's work is done (scored, or plain to see: the object lies flat) and the
            // object is still in the picking tote, where a person would reach for it.
            DisturbKind::KnockBack => {
                let o = &view.object;
                (stage > self.target || geom::rest(o).tilt < KNOCK_FLAT)
                    && view.geometry.pick_tote.contains_xy(o.pose.pos, 0.0)
            }
            DisturbKind::Nudge => {
                self.gripped |= stage == self.target && view.tool.attached;
                let done = stage > self.target || self.gripped;
                let top = geom::top_point(&view.object)[2];
                done && !view.tool.attached
                    && !view.tool.in_contact
                    && view.tool.pose.pos[2] > top + 0.02
            }
        };
        if !possible {
            return Ok(None);
        }
        // Knock-back and nudge wait their delay from the first step they were possible.
        if step < *self.since.get_or_insert(step) + self.delay {
            return Ok(None);
        }
        match kind {
            DisturbKind::KnockBack => {
                // Put back as flip's own scenes lean it, on a wall drawn for this episode.
                let leaning = match self.leaning {
                    Some(pose) => pose,
                    None => {
                        let scene = skills[self.target].sample_scene(
                            self.rng.next_u64(),
                            spec.object,
                            &cell::geometry(),
                            spec.goal,
                        )?;
                        *self.leaning.insert(scene.object_pose)
                    }
                };
                if !clear_of(&view.tool.pose, &leaning, spec) {
                    return Ok(None);
                }
                cell.teleport_object(&leaning);
            }
            DisturbKind::Nudge => cell.teleport_object(&super::redo::off_corner(
                &view.object.pose,
                spec.goal,
                &mut self.rng,
                NUDGE_MAIN,
                NUDGE_SIDE,
                NUDGE_YAW,
            )),
            DisturbKind::PreFlipped | DisturbKind::Drop => unreachable!("returned above"),
        }
        self.mark(step);
        Ok(Some(self.target))
    }

    /// [`poll`](Self::poll) with the scorer's state, sending scoring back and noting the
    /// disturbance in `out` when one is done now.
    pub fn disturb(
        &mut self,
        cell: &mut Cell,
        skills: &mut [SkillHandle],
        spec: &EpisodeSpec,
        scorer: &mut Scorer,
        out: &mut Outcome,
    ) -> Result<bool, PluginFault> {
        if self.pending().is_none() && self.rewind_at.is_none() {
            return Ok(false);
        }
        let rewind = self.poll(cell, skills, spec, scorer.stage())?;
        out.disturbance = self.record.clone();
        let Some(stage) = rewind else {
            return Ok(false);
        };
        scorer.rewind(stage, cell.steps());
        Ok(true)
    }
}

/// Whether the tool at `tool` is clear of an object put at `pose`.
fn clear_of(tool: &Pose, pose: &Pose, spec: &EpisodeSpec) -> bool {
    let reach = spec.object.half_extents.iter().copied().fold(0.0, f32::max) + CLEARANCE;
    geom::norm(geom::sub(tool.pos, pose.pos)) > reach
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_seeded_and_follow_the_rate() {
        let d = Disturbances {
            kinds: vec![DisturbKind::Drop, DisturbKind::Nudge],
            rate: 0.5,
        };
        let draws: Vec<_> = (0..2000).map(|s| d.draw(s)).collect();
        assert_eq!(draws, (0..2000).map(|s| d.draw(s)).collect::<Vec<_>>());
        let drawn = draws.iter().flatten().count();
        assert!((850..1150).contains(&drawn), "{drawn}");
        let drops = draws
            .iter()
            .flatten()
            .filter(|x| x.kind == DisturbKind::Drop)
            .count();
        assert!(
            drops > drawn / 3 && drops < 2 * drawn / 3,
            "{drops} of {drawn}"
        );
        assert!((0..100).all(|s| Disturbances::default().draw(s).is_none()));
        let all = Disturbances {
            kinds: vec![DisturbKind::KnockBack],
            rate: 1.0,
        };
        assert!((0..100).all(|s| all.draw(s).is_some()));
        // A kind named three times is drawn three times as often (`--disturb` weights).
        let weighted = Disturbances {
            kinds: vec![
                DisturbKind::Drop,
                DisturbKind::Nudge,
                DisturbKind::Nudge,
                DisturbKind::Nudge,
            ],
            rate: 1.0,
        };
        let nudges = (0..2000)
            .filter(|&s| weighted.draw(s).unwrap().kind == DisturbKind::Nudge)
            .count();
        assert!((1350..1650).contains(&nudges), "{nudges} of 2000");
    }

    #[test]
    fn a_kind_needs_its_skills_in_order() {
        let file = std::path::Path::new("tasks/t.toml");
        let d = |kind| Disturbances {
            kinds: vec![kind],
            rate: 1.0,
        };
        let main = ["flip", "pick", "pack", "push"];
        for kind in DisturbKind::ALL {
            assert!(d(kind).check(&main, file).is_ok(), "{kind:?}");
        }
        let center = ["center", "pick", "pack", "push"];
        let err = d(DisturbKind::KnockBack)
            .check(&center, file)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("knock-back") && err.contains("tasks/t.toml"),
            "{err}"
        );
        assert!(d(DisturbKind::Drop).check(&["pack", "pick"], file).is_err());
        assert!(d(DisturbKind::Nudge).check(&center, file).is_ok());
    }
}
