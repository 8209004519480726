//! Evaluation reports: what `report.json` holds, and how it is made from the episodes
//! (`text.rs` writes the terminal's table and `report.md`, `html.rs` `report.html`).

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::stats;
use crate::task::GoalMode;

use crate::episode::{FinalObject, Handover, Inference, Outcome};
use crate::shard::Shard;

/// Rates over a group of episodes.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Summary {
    pub episodes: usize,
    pub task_completion: f64,
    /// Skill name → completion rate (done: its success test held, or a later skill's did
    /// first and the task went on past it).
    pub skills: BTreeMap<String, f64>,
    /// Skill name → how often the skill's own success test held (the strict count).
    pub skills_own_test: BTreeMap<String, f64>,
    /// "skill/segment" → completion rate, for skills with more than one segment.
    pub segments: BTreeMap<String, f64>,
    /// Mean execution steps over the completed episodes (None when none completed).
    pub mean_execution_steps: Option<f64>,
    /// The Wilson 95% interval of each rate above: `task`, each skill, each
    /// `skill/segment` (see [`stats::wilson`]).
    #[serde(default)]
    pub intervals: BTreeMap<String, [f64; 2]>,
}

/// Successes among `n` at `rate` (rates are counts over `n`).
pub(super) fn count(rate: f64, n: usize) -> usize {
    (rate * n as f64).round() as usize
}

/// The Wilson intervals of a group's rates, keyed as [`Summary::intervals`].
fn intervals_of(
    n: usize,
    task: f64,
    skills: &BTreeMap<String, f64>,
    segments: &BTreeMap<String, f64>,
) -> BTreeMap<String, [f64; 2]> {
    let mut out = BTreeMap::new();
    out.insert("task".to_string(), stats::wilson(count(task, n), n));
    for (k, r) in skills.iter().chain(segments) {
        out.insert(k.clone(), stats::wilson(count(*r, n), n));
    }
    out
}

/// One episode in the report.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EpisodeEntry {
    pub seed: u64,
    pub object: String,
    pub goal: String,
    pub completed: bool,
    pub execution_steps: Option<u64>,
    pub total_steps: u64,
    /// Skills done: their success test held, or a later skill's did first.
    pub skills_completed: Vec<String>,
    /// Skills whose own success test held (the strict count).
    pub skills_own_test: Vec<String>,
    /// "skill/segment" of the multi-segment skills' segments done.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments_completed: Vec<String>,
    pub failure: Option<String>,
    /// It failed because a call into a plugin failed (the failure names the file and call).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub plugin_fault: bool,
    /// Model policies: where the object was at the end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_object: Option<FinalObject>,
    /// Model policies: every inference's chosen skill and ρ.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inferences: Vec<Inference>,
    /// Where each skill took over (`regress --starts` replays them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub handovers: Vec<Handover>,
    /// What the world did to the episode, and when (`eval --disturb`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disturbance: Option<crate::episode::Disturbed>,
    /// A task of several sequences: the start region and the ordering that ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start: Option<crate::episode::TakenStart>,
    /// How often the stall watchdog rewound the tool (closed loop, MuST).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub rewinds: usize,
}

/// One column of the paper-style table: its header and how a group's summary fills it.
pub(super) type Column = (String, Box<dyn Fn(&Summary) -> f64>);

/// The whole report.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Report {
    pub policy: String,
    pub task: String,
    pub seed: u64,
    pub episodes: usize,
    pub task_completion: f64,
    /// Episodes that failed because a plugin call failed (panicked, refused, crashed or
    /// hung): `eval` then exits with status 3.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub plugin_faults: usize,
    /// Why the run stopped before its last episode (an in-process plugin call hung); the
    /// report holds the episodes finished by then, and `--resume` continues the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopped: Option<String>,
    pub skills: BTreeMap<String, f64>,
    /// How often each skill's own success test held (see [`Summary::skills_own_test`]).
    pub skills_own_test: BTreeMap<String, f64>,
    pub segments: BTreeMap<String, f64>,
    pub mean_execution_steps: Option<f64>,
    /// The Wilson 95% interval of each rate: `task`, each skill, each `skill/segment`.
    #[serde(default)]
    pub intervals: BTreeMap<String, [f64; 2]>,
    pub per_goal: BTreeMap<String, Summary>,
    pub per_object: BTreeMap<String, Summary>,
    /// The task's skills in sequence order, with their segments: the table's columns.
    pub sequence: SegmentNames,
    /// Which part of a sharded evaluation this is (`eval --shard`); absent for a whole run,
    /// which is what `must merge` makes of the parts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub episode_results: Vec<EpisodeEntry>,
    /// Progress plots and episode animations beside the report, by episode number.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub figures: Vec<Figure>,
    /// How a learned policy's closed loop ran (absent for the experts), so that a report
    /// says which settings produced it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closed_loop: Option<ClosedLoop>,
    /// The `--camera-noise` the episodes ran under (absent: the exact camera).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_noise: Option<String>,
    /// Where a learned policy ran (`cpu`, `cuda:0`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
    /// The disturbed episodes (`eval --disturb`): drawn, disturbed, completed, per kind.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disturbed: Option<super::disturbed::Disturbed>,
    /// Per skill, the episodes in which ProGSS redid it or never chose it (MuST only).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub choices: BTreeMap<String, super::disturbed::SkillChoices>,
    /// A task of several sequences: per start region, per ordering that ran, the episodes
    /// and those completed.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub sequences: super::sequences::Sequences,
    /// Other policies evaluated on the same episodes (e.g. the single-head baseline).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub baselines: Vec<Report>,
    /// Against each baseline: mean execution steps over the episodes both completed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub comparisons: Vec<Comparison>,
}

/// The closed-loop settings of a model's evaluation (the `eval` flags of the same names).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ClosedLoop {
    pub infer_every: usize,
    /// Run open loop (`--control open-loop`): one look a skill, its trajectory's waypoints
    /// each held at most this many control steps; absent: closed loop.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop: Option<usize>,
    pub ensemble: Option<f32>,
    /// ProGSS's hysteresis and the termination threshold θ it used per skill (MuST only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hysteresis: Option<f32>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub thresholds: BTreeMap<String, f32>,
    /// ProGSS hysteresis of the skills that have one of their own.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub skill_hysteresis: BTreeMap<String, f32>,
    /// How the goal was given (absent: the instruction).
    #[serde(default, skip_serializing_if = "GoalMode::is_language")]
    pub goal_mode: GoalMode,
    /// The stall watchdog's window, steps (absent: no watchdog).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rewind_after: Option<u64>,
    /// ProGSS's `--redo-after` looks, where more than one (absent: the paper's rule).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub redo_after: Option<usize>,
}

/// A file beside the report that shows one episode.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Figure {
    /// Path relative to the report's folder.
    pub file: String,
    /// The episode's number in the run (its index in `episode_results`).
    pub episode: usize,
    pub seed: u64,
    /// An animation's frame count (one per inference); absent for a still plot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames: Option<usize>,
}

/// Execution time of two policies on the episodes both completed.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Comparison {
    pub baseline: String,
    pub both_completed: usize,
    pub mean_execution_steps: Option<f64>,
    pub baseline_mean_execution_steps: Option<f64>,
    /// 1 − ours/baseline: how much faster (positive) this policy is.
    pub speedup: Option<f64>,
    /// Two-sided Fisher exact test of the two task completions on these episodes.
    #[serde(default = "one")]
    pub task_completion_p: f64,
    /// The same per skill (and `skill/segment`).
    #[serde(default)]
    pub skills_p: BTreeMap<String, f64>,
    /// The same for the disturbed episodes' completion, overall (`all`) and per kind.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub disturbed_p: BTreeMap<String, f64>,
}

fn one() -> f64 {
    1.0
}

impl Comparison {
    /// "12.3% faster" or "6.4% slower", for people.
    pub fn speed_words(speedup: f64) -> String {
        if speedup >= 0.0 {
            format!("{:.1}% faster", speedup * 100.0)
        } else {
            format!("{:.1}% slower", -speedup * 100.0)
        }
    }

    pub fn new(ours: &Report, base: &Report) -> Comparison {
        let pairs: Vec<(f64, f64)> = ours
            .episode_results
            .iter()
            .zip(&base.episode_results)
            .filter_map(|(a, b)| Some((a.execution_steps? as f64, b.execution_steps? as f64)))
            .collect();
        let n = pairs.len();
        let mean = |f: &dyn Fn(&(f64, f64)) -> f64| {
            (n > 0).then(|| pairs.iter().map(f).sum::<f64>() / n as f64)
        };
        let (a, b) = (mean(&|p| p.0), mean(&|p| p.1));
        let (n1, n2) = (ours.episodes, base.episodes);
        let p = |x: f64, y: f64| stats::fisher_two_sided(count(x, n1), n1, count(y, n2), n2);
        let skills_p = ours
            .skills
            .iter()
            .chain(&ours.segments)
            .filter_map(|(k, &x)| {
                let y = base.skills.get(k).or_else(|| base.segments.get(k))?;
                Some((k.clone(), p(x, *y)))
            })
            .collect();
        Comparison {
            baseline: base.policy.clone(),
            both_completed: n,
            mean_execution_steps: a,
            baseline_mean_execution_steps: b,
            speedup: a.zip(b).map(|(a, b)| 1.0 - a / b),
            task_completion_p: p(ours.task_completion, base.task_completion),
            skills_p,
            disturbed_p: match (&ours.disturbed, &base.disturbed) {
                (Some(a), Some(b)) => a.p_against(b),
                _ => BTreeMap::new(),
            },
        }
    }
}

/// Multi-segment skills' segment names, "skill/segment", in order.
pub type SegmentNames = Vec<(String, Vec<String>)>;

/// Rates over a group of report entries.
pub fn summarize(entries: &[&EpisodeEntry], segment_names: &SegmentNames) -> Summary {
    let n = entries.len().max(1) as f64;
    let rate =
        |f: &dyn Fn(&EpisodeEntry) -> bool| entries.iter().filter(|e| f(e)).count() as f64 / n;
    let has = |list: &[String], name: &str| list.iter().any(|s| s == name);
    let mut skills = BTreeMap::new();
    let mut skills_own_test = BTreeMap::new();
    let mut segments = BTreeMap::new();
    for (name, segs) in segment_names {
        skills.insert(name.clone(), rate(&|e| has(&e.skills_completed, name)));
        skills_own_test.insert(name.clone(), rate(&|e| has(&e.skills_own_test, name)));
        if segs.len() > 1 {
            for s in segs {
                let key = format!("{name}/{s}");
                segments.insert(key.clone(), rate(&|e| has(&e.segments_completed, &key)));
            }
        }
    }
    let done: Vec<f64> = entries
        .iter()
        .filter_map(|e| e.execution_steps)
        .map(|s| s as f64)
        .collect();
    let task_completion = rate(&|e| e.completed);
    Summary {
        episodes: entries.len(),
        task_completion,
        intervals: intervals_of(entries.len(), task_completion, &skills, &segments),
        skills,
        skills_own_test,
        segments,
        mean_execution_steps: (!done.is_empty())
            .then(|| done.iter().sum::<f64>() / done.len() as f64),
    }
}

impl EpisodeEntry {
    /// The report's entry for one episode's outcome (and its inferences, for a model).
    pub fn of(o: &Outcome, inferences: Vec<Inference>, names: &SegmentNames) -> EpisodeEntry {
        let segments_completed = names
            .iter()
            .zip(&o.skills)
            .filter(|((_, segs), _)| segs.len() > 1)
            .flat_map(|((name, segs), s)| {
                segs.iter()
                    .zip(&s.segments)
                    .filter(|(_, done)| **done)
                    .map(move |(seg, _)| format!("{name}/{seg}"))
            })
            .collect();
        EpisodeEntry {
            seed: o.seed,
            object: o.object.clone(),
            goal: o.goal.name().to_string(),
            completed: o.completed,
            execution_steps: o.execution_steps,
            total_steps: o.total_steps,
            skills_completed: o.skill_names(|s| s.completed),
            skills_own_test: o.skill_names(|s| s.own_test),
            segments_completed,
            failure: o.failure.clone(),
            plugin_fault: o.plugin_fault,
            final_object: o.final_object,
            inferences,
            handovers: o.handovers.clone(),
            disturbance: o.disturbance.clone(),
            start: o.start.clone(),
            rewinds: o.rewinds,
        }
    }
}

impl ClosedLoop {
    /// "new chunk every 10 steps; ProGSS θ: flip 0.97, …, hysteresis 0 (center 0.4)".
    pub fn describe(&self) -> String {
        let mut d = match self.open_loop {
            Some(hold) => format!(
                "open loop: one look a skill, its whole trajectory run as waypoints (each held until reached, at most {hold} steps)"
            ),
            None => format!("new chunk every {} steps", self.infer_every),
        };
        if let Some(e) = self.ensemble {
            let _ = write!(d, ", temporal ensembling (decay {e})");
        }
        if let Some(h) = self.hysteresis {
            let thetas: Vec<String> = self
                .thresholds
                .iter()
                .map(|(s, t)| format!("{s} {t}"))
                .collect();
            let _ = write!(d, "; ProGSS θ: {}, hysteresis {h}", thetas.join(", "));
            for (s, m) in &self.skill_hysteresis {
                let _ = write!(d, " ({s} {m})");
            }
            if let Some(n) = self.redo_after {
                let _ = write!(d, ", a done skill taken up again after {n} looks under θ");
            }
        }
        if let Some(n) = self.rewind_after {
            let _ = write!(
                d,
                "; the tool rewound to the chosen skill's hand-over after {n} steps of standing ρ at the workspace's edge"
            );
        }
        d
    }
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl Report {
    /// The whole run's rates, as one group.
    pub fn total(&self) -> Summary {
        Summary {
            episodes: self.episodes,
            task_completion: self.task_completion,
            skills: self.skills.clone(),
            skills_own_test: self.skills_own_test.clone(),
            segments: self.segments.clone(),
            mean_execution_steps: self.mean_execution_steps,
            intervals: self.intervals.clone(),
        }
    }

    /// The Wilson 95% interval of the task completion.
    pub fn task_interval(&self) -> [f64; 2] {
        stats::wilson(count(self.task_completion, self.episodes), self.episodes)
    }

    /// Record the camera noise of the run, on this report and its baselines.
    pub fn set_camera_noise(&mut self, camera: crate::cell::CameraNoise) {
        let spec = (!camera.is_exact()).then(|| camera.to_string());
        self.camera_noise = spec.clone();
        for b in &mut self.baselines {
            b.camera_noise = spec.clone();
        }
    }

    pub fn new(
        policy: &str,
        task: &str,
        seed: u64,
        outcomes: &[Outcome],
        names: &SegmentNames,
    ) -> Report {
        Report::with_inferences(policy, task, seed, outcomes, &[], names)
    }

    /// A report that also lists each episode's inferences (chosen skill and ρ).
    pub fn with_inferences(
        policy: &str,
        task: &str,
        seed: u64,
        outcomes: &[Outcome],
        inferences: &[Vec<Inference>],
        names: &SegmentNames,
    ) -> Report {
        let entries = outcomes
            .iter()
            .enumerate()
            .map(|(i, o)| {
                EpisodeEntry::of(o, inferences.get(i).cloned().unwrap_or_default(), names)
            })
            .collect();
        Report::from_entries(policy, task, seed, entries, names)
    }

    /// The report of these episodes: every rate is computed from the entries, so a report
    /// merged from shards is computed exactly as the whole run's.
    pub fn from_entries(
        policy: &str,
        task: &str,
        seed: u64,
        entries: Vec<EpisodeEntry>,
        names: &SegmentNames,
    ) -> Report {
        let all: Vec<&EpisodeEntry> = entries.iter().collect();
        let total = summarize(&all, names);
        let group = |key: &dyn Fn(&EpisodeEntry) -> String| {
            let mut groups: BTreeMap<String, Vec<&EpisodeEntry>> = BTreeMap::new();
            for e in &entries {
                groups.entry(key(e)).or_default().push(e);
            }
            groups
                .into_iter()
                .map(|(k, v)| (k, summarize(&v, names)))
                .collect::<BTreeMap<_, _>>()
        };
        Report {
            policy: policy.to_string(),
            task: task.to_string(),
            seed,
            episodes: entries.len(),
            task_completion: total.task_completion,
            plugin_faults: entries.iter().filter(|e| e.plugin_fault).count(),
            stopped: None,
            skills: total.skills,
            skills_own_test: total.skills_own_test,
            segments: total.segments,
            mean_execution_steps: total.mean_execution_steps,
            intervals: total.intervals,
            per_goal: group(&|e| e.goal.clone()),
            per_object: group(&|e| e.object.clone()),
            sequence: names.clone(),
            shard: None,
            closed_loop: None,
            device: None,
            camera_noise: None,
            disturbed: super::disturbed::Disturbed::of(&entries),
            choices: super::disturbed::skill_choices(&entries, names),
            sequences: super::sequences::of(&entries),
            episode_results: entries,
            figures: Vec::new(),
            baselines: Vec::new(),
            comparisons: Vec::new(),
        }
    }

    /// The table's completion columns, in sequence order: each single-segment skill, and
    /// each segment of the others.
    pub(super) fn completion_columns(&self) -> Vec<Column> {
        let mut cols: Vec<Column> = Vec::new();
        for (name, segs) in &self.sequence {
            if segs.len() > 1 {
                for s in segs {
                    let key = format!("{name}/{s}");
                    let k = key.clone();
                    cols.push((key, Box::new(move |m: &Summary| m.segments[&k])));
                }
            } else {
                let n = name.clone();
                cols.push((name.clone(), Box::new(move |m: &Summary| m.skills[&n])));
            }
        }
        cols
    }
}
