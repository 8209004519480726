//! The report's account of `eval --disturb`: how many episodes were disturbed and
//! completed, per kind, and what ProGSS did about it (which skills it redid or skipped).

use std::collections::BTreeMap;
use std::fmt::Write;

use serde::{Deserialize, Serialize};

use super::report::EpisodeEntry;
use super::stats;
use crate::episode::{DisturbKind, Inference};

/// Counts over a group of episodes that drew a disturbance.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Tally {
    /// Episodes that drew one.
    pub drawn: usize,
    /// Of them, those disturbed: the episode reached the disturbance's moment (the skill it
    /// undoes had succeeded, say). Rates below are over these.
    pub episodes: usize,
    pub completed: usize,
    /// Wilson 95% interval of `completed / episodes`.
    pub interval: [f64; 2],
    /// Disturbed episodes in which ProGSS ran the skill called on from the disturbance on
    /// (for `pre-flipped`: never chose it). Absent for a policy without a selector.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub responded: Option<usize>,
}

/// `report.json`'s `disturbed`.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Disturbed {
    #[serde(flatten)]
    pub all: Tally,
    pub per_kind: BTreeMap<DisturbKind, Tally>,
}

/// Per skill: the episodes in which ProGSS took it up again after another (or after all
/// were done), and those in which it never chose it.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct SkillChoices {
    pub redone: usize,
    pub skipped: usize,
}

/// The runs of one skill in an episode's inferences: `(skill, first step)` for each stretch
/// of inferences that chose the same (`None`: all done, or no selector).
fn runs(inferences: &[Inference]) -> Vec<(Option<&str>, u64)> {
    let mut out: Vec<(Option<&str>, u64)> = Vec::new();
    for i in inferences {
        let chosen = i.chosen.as_deref();
        if out.last().is_none_or(|(c, _)| *c != chosen) {
            out.push((chosen, i.step));
        }
    }
    out
}

/// Whether the episode's inferences chose skills at all (MuST).
fn selects(e: &EpisodeEntry) -> bool {
    e.inferences.iter().any(|i| i.chosen.is_some())
}

/// Whether ProGSS met `e`'s disturbance: it ran the skill called on at some look from the
/// disturbance on (to redo: taken up again, or kept on when it was still running), or never
/// chose it (to skip).
fn responded(e: &EpisodeEntry) -> Option<bool> {
    let d = e.disturbance.as_ref()?;
    let step = d.step?;
    let chose = |i: &&Inference| i.chosen.as_deref() == Some(d.skill.as_str());
    Some(if d.kind.redoes() {
        e.inferences
            .iter()
            .filter(|i| i.step >= step)
            .any(|i| chose(&i))
    } else {
        !e.inferences.iter().any(|i| chose(&i))
    })
}

fn tally<'a>(entries: impl Iterator<Item = &'a EpisodeEntry>, selector: bool) -> Tally {
    let mut t = Tally::default();
    let mut responded_n = 0;
    for e in entries {
        t.drawn += 1;
        if e.disturbance.as_ref().is_some_and(|d| d.step.is_some()) {
            t.episodes += 1;
            t.completed += e.completed as usize;
            responded_n += (responded(e) == Some(true) && selector) as usize;
        }
    }
    t.interval = stats::wilson(t.completed, t.episodes);
    t.responded = selector.then_some(responded_n);
    t
}

impl Disturbed {
    /// The account of `entries`, or `None` when none drew a disturbance.
    pub fn of(entries: &[EpisodeEntry]) -> Option<Disturbed> {
        let drawn: Vec<&EpisodeEntry> =
            entries.iter().filter(|e| e.disturbance.is_some()).collect();
        if drawn.is_empty() {
            return None;
        }
        let selector = entries.iter().any(selects);
        let mut per_kind = BTreeMap::new();
        for kind in DisturbKind::ALL {
            let of_kind: Vec<&EpisodeEntry> = drawn
                .iter()
                .copied()
                .filter(|e| e.disturbance.as_ref().is_some_and(|d| d.kind == kind))
                .collect();
            if !of_kind.is_empty() {
                per_kind.insert(kind, tally(of_kind.into_iter(), selector));
            }
        }
        Some(Disturbed {
            all: tally(drawn.into_iter(), selector),
            per_kind,
        })
    }

    /// Two-sided Fisher exact tests of the disturbed episodes' completion against
    /// `base`'s, overall (`all`) and per kind.
    pub fn p_against(&self, base: &Disturbed) -> BTreeMap<String, f64> {
        let p = |a: &Tally, b: &Tally| {
            stats::fisher_two_sided(a.completed, a.episodes, b.completed, b.episodes)
        };
        let mut out = BTreeMap::from([("all".to_string(), p(&self.all, &base.all))]);
        for (kind, t) in &self.per_kind {
            if let Some(b) = base.per_kind.get(kind) {
                out.insert(kind.name().to_string(), p(t, b));
            }
        }
        out
    }

    /// Each kind's tally, named with the skill it calls on, then all of them.
    pub fn rows(&self) -> impl Iterator<Item = (String, &Tally)> {
        self.per_kind
            .iter()
            .map(|(k, t)| (format!("{} ({})", k.name(), k.skill()), t))
            .chain(std::iter::once(("all".to_string(), &self.all)))
    }

    /// The report.md section.
    pub fn markdown(&self) -> String {
        let mut md = String::from(
            "\n## Disturbed episodes (`--disturb`)\n\n| kind | drawn | disturbed | completed | % | 95% interval | ProGSS redid (skipped) the skill |\n| --- | --- | --- | --- | --- | --- | --- |\n",
        );
        for (name, t) in self.rows() {
            let pct = |x: f64| x * 100.0;
            let rate = t.completed as f64 / t.episodes.max(1) as f64;
            let _ = writeln!(
                md,
                "| {name} | {} | {} | {} | {:.1} | {:.1}–{:.1} | {} |",
                t.drawn,
                t.episodes,
                t.completed,
                pct(rate),
                pct(t.interval[0]),
                pct(t.interval[1]),
                t.responded.map_or("–".to_string(), |r| r.to_string()),
            );
        }
        md
    }
}

/// Per skill of `sequence`, how often ProGSS redid or skipped it; empty for a policy
/// without a selector.
pub fn skill_choices(
    entries: &[EpisodeEntry],
    sequence: &[(String, Vec<String>)],
) -> BTreeMap<String, SkillChoices> {
    if !entries.iter().any(selects) {
        return BTreeMap::new();
    }
    sequence
        .iter()
        .map(|(name, _)| {
            let mut c = SkillChoices::default();
            for e in entries {
                let n = runs(&e.inferences)
                    .iter()
                    .filter(|r| r.0 == Some(name.as_str()))
                    .count();
                c.redone += (n > 1) as usize;
                c.skipped += (n == 0) as usize;
            }
            (name.clone(), c)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::Disturbed as Done;

    fn inference(step: u64, chosen: Option<&str>) -> Inference {
        Inference {
            step,
            chosen: chosen.map(str::to_string),
            segment: None,
            progress: Vec::new(),
            tool: [0.0; 3],
            target: [0.0; 3],
            suction: 0,
        }
    }

    fn entry(kind: DisturbKind, step: Option<u64>, chosen: &[(u64, Option<&str>)]) -> EpisodeEntry {
        let mut e: EpisodeEntry = serde_json::from_value(serde_json::json!({
            "seed": 1, "object": "long-box", "goal": "top-left", "completed": true,
            "execution_steps": 900, "total_steps": 900, "skills_completed": [],
            "skills_own_test": [], "failure": null
        }))
        .expect("a minimal entry");
        e.disturbance = Some(Done {
            kind,
            skill: kind.skill().into(),
            step,
        });
        e.inferences = chosen.iter().map(|&(s, c)| inference(s, c)).collect();
        e
    }

    #[test]
    fn a_redo_is_the_skill_run_from_the_disturbance_on() {
        let flip_pick = [(0, Some("flip")), (10, Some("pick")), (20, Some("flip"))];
        assert_eq!(
            responded(&entry(DisturbKind::KnockBack, Some(20), &flip_pick)),
            Some(true)
        );
        // Flip was still running when the object was knocked back, and kept on: redone.
        let still = [(0, Some("flip")), (20, Some("flip")), (30, Some("pick"))];
        assert_eq!(
            responded(&entry(DisturbKind::KnockBack, Some(20), &still)),
            Some(true)
        );
        // It went on to pick as if nothing had happened: not redone.
        let on = [(0, Some("flip")), (20, Some("pick")), (30, Some("pack"))];
        assert_eq!(
            responded(&entry(DisturbKind::KnockBack, Some(20), &on)),
            Some(false)
        );
        let skipped = [(0, Some("pick")), (10, Some("pack"))];
        assert_eq!(
            responded(&entry(DisturbKind::PreFlipped, Some(0), &skipped)),
            Some(true)
        );
        assert_eq!(
            responded(&entry(DisturbKind::PreFlipped, Some(0), &flip_pick)),
            Some(false)
        );
        assert_eq!(responded(&entry(DisturbKind::Drop, None, &flip_pick)), None);
    }

    #[test]
    fn tallies_count_only_disturbed_episodes() {
        let chosen = [(0, Some("push")), (10, None), (20, Some("push"))];
        let mut failed = entry(DisturbKind::Nudge, Some(15), &chosen);
        failed.completed = false;
        let entries = vec![
            entry(DisturbKind::Nudge, Some(15), &chosen),
            failed,
            entry(DisturbKind::Nudge, None, &chosen),
        ];
        let d = Disturbed::of(&entries).expect("drawn");
        assert_eq!((d.all.drawn, d.all.episodes, d.all.completed), (3, 2, 1));
        assert_eq!(d.all.responded, Some(2));
        assert_eq!(d.per_kind[&DisturbKind::Nudge], d.all);
        let names = vec![("push".to_string(), Vec::new())];
        assert_eq!(skill_choices(&entries, &names)["push"].redone, 3);
        assert!(Disturbed::of(&[]).is_none());
    }
}
