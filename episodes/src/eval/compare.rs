//! Pooling evaluation reports: several seed sets of one model, several training draws of
//! one recipe, one table with every rate's interval and the test between the recipes.
//! A 40-episode rate is about ±10 points, so a claim rests on the pooled episodes.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use super::report::Report;
use super::stats::{fisher_two_sided, wilson};

/// One model (a report's policy label, e.g. `must (models/default)`) over every report it
/// appears in.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ModelRow {
    pub model: String,
    /// `must`, `single-head`: the recipe the model is a draw of.
    pub kind: String,
    /// The seeds of the reports pooled.
    pub seeds: Vec<u64>,
    pub episodes: usize,
    pub completed: usize,
    pub rate: f64,
    pub interval: [f64; 2],
    pub mean_execution_steps: Option<f64>,
}

/// Every draw of one recipe, pooled.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct KindRow {
    pub kind: String,
    pub models: usize,
    pub episodes: usize,
    pub completed: usize,
    /// The pooled rate and its interval.
    pub rate: f64,
    pub interval: [f64; 2],
    /// The mean and the least of the models' own rates.
    pub mean_of_models: f64,
    pub worst_model: f64,
}

/// Execution steps of two recipes on the episodes both completed, paired within reports.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Paired {
    pub kind: String,
    pub baseline: String,
    /// Episodes the two p-values and step counts are over.
    pub both_completed: usize,
    pub mean_execution_steps: Option<f64>,
    pub baseline_mean_execution_steps: Option<f64>,
    /// 1 − ours/baseline.
    pub fewer_steps: Option<f64>,
    /// Two-sided Fisher exact test of the pooled task completions.
    pub task_completion_p: f64,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Comparison {
    pub models: Vec<ModelRow>,
    pub kinds: Vec<KindRow>,
    pub paired: Vec<Paired>,
}

/// The recipe of a report's policy label: the words before ` (`.
fn kind_of(label: &str) -> String {
    label.split(" (").next().unwrap_or(label).to_string()
}

/// Pool `reports` (each with its baselines) by model, then by recipe.
pub fn compare(reports: &[Report]) -> Comparison {
    let mut by_model: BTreeMap<String, ModelRow> = BTreeMap::new();
    let mut steps: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    let mut order = Vec::new();
    for report in reports {
        for r in std::iter::once(report).chain(&report.baselines) {
            let row = by_model.entry(r.policy.clone()).or_insert_with(|| {
                order.push(r.policy.clone());
                ModelRow {
                    model: r.policy.clone(),
                    kind: kind_of(&r.policy),
                    seeds: Vec::new(),
                    episodes: 0,
                    completed: 0,
                    rate: 0.0,
                    interval: [0.0, 1.0],
                    mean_execution_steps: None,
                }
            });
            row.seeds.push(r.seed);
            row.episodes += r.episode_results.len();
            row.completed += r.episode_results.iter().filter(|e| e.completed).count();
            steps
                .entry(r.policy.clone())
                .or_default()
                .extend(r.episode_results.iter().filter_map(|e| e.execution_steps));
        }
    }
    let mean = |v: &[u64]| (!v.is_empty()).then(|| v.iter().sum::<u64>() as f64 / v.len() as f64);
    let models: Vec<ModelRow> = order
        .iter()
        .map(|m| {
            let mut row = by_model[m].clone();
            row.rate = row.completed as f64 / row.episodes.max(1) as f64;
            row.interval = wilson(row.completed, row.episodes);
            row.mean_execution_steps = mean(&steps[m]);
            row
        })
        .collect();
    let mut kinds: Vec<KindRow> = Vec::new();
    for m in &models {
        if kinds.iter().any(|k| k.kind == m.kind) {
            continue;
        }
        let draws: Vec<&ModelRow> = models.iter().filter(|x| x.kind == m.kind).collect();
        let episodes = draws.iter().map(|d| d.episodes).sum();
        let completed = draws.iter().map(|d| d.completed).sum();
        kinds.push(KindRow {
            kind: m.kind.clone(),
            models: draws.len(),
            episodes,
            completed,
            rate: completed as f64 / usize::max(episodes, 1) as f64,
            interval: wilson(completed, episodes),
            mean_of_models: draws.iter().map(|d| d.rate).sum::<f64>() / draws.len() as f64,
            worst_model: draws.iter().map(|d| d.rate).fold(1.0, f64::min),
        });
    }
    // Paired steps: within each report, the first policy against each baseline.
    let mut pairs: BTreeMap<(String, String), (Vec<u64>, Vec<u64>)> = BTreeMap::new();
    for report in reports {
        for b in &report.baselines {
            let key = (kind_of(&report.policy), kind_of(&b.policy));
            let e = pairs.entry(key).or_default();
            for (x, y) in report.episode_results.iter().zip(&b.episode_results) {
                if let (Some(sx), Some(sy)) = (x.execution_steps, y.execution_steps) {
                    e.0.push(sx);
                    e.1.push(sy);
                }
            }
        }
    }
    let paired = pairs
        .into_iter()
        .map(|((kind, baseline), (ours, theirs))| {
            let find = |k: &str| kinds.iter().find(|r| r.kind == k);
            let p = match (find(&kind), find(&baseline)) {
                (Some(a), Some(b)) => {
                    fisher_two_sided(a.completed, a.episodes, b.completed, b.episodes)
                }
                _ => 1.0,
            };
            let (a, b) = (mean(&ours), mean(&theirs));
            Paired {
                kind,
                baseline,
                both_completed: ours.len(),
                mean_execution_steps: a,
                baseline_mean_execution_steps: b,
                fewer_steps: a.zip(b).map(|(a, b)| 1.0 - a / b),
                task_completion_p: p,
            }
        })
        .collect();
    Comparison {
        models,
        kinds,
        paired,
    }
}

fn pct(x: f64) -> String {
    format!("{:.1}%", x * 100.0)
}

fn interval(i: [f64; 2]) -> String {
    format!("{:.1}–{:.1}%", i[0] * 100.0, i[1] * 100.0)
}

impl Comparison {
    /// Markdown tables: per model, per recipe, and the paired comparison.
    pub fn markdown(&self) -> String {
        let mut md = String::from(
            "| model | seed sets | completed | rate | 95% interval | exec steps |\n| --- | --- | --- | --- | --- | --- |\n",
        );
        for m in &self.models {
            let seeds: Vec<String> = m.seeds.iter().map(u64::to_string).collect();
            let _ = writeln!(
                md,
                "| {} | {} | {}/{} | {} | {} | {} |",
                m.model,
                seeds.join(", "),
                m.completed,
                m.episodes,
                pct(m.rate),
                interval(m.interval),
                m.mean_execution_steps
                    .map_or("–".into(), |s| format!("{s:.0}"))
            );
        }
        md.push_str("\n| recipe | draws | pooled | rate | 95% interval | mean of draws | worst draw |\n| --- | --- | --- | --- | --- | --- | --- |\n");
        for k in &self.kinds {
            let _ = writeln!(
                md,
                "| {} | {} | {}/{} | {} | {} | {} | {} |",
                k.kind,
                k.models,
                k.completed,
                k.episodes,
                pct(k.rate),
                interval(k.interval),
                pct(k.mean_of_models),
                pct(k.worst_model)
            );
        }
        for p in &self.paired {
            let steps = match (p.mean_execution_steps, p.baseline_mean_execution_steps) {
                (Some(a), Some(b)) => format!(
                    "{a:.0} against {b:.0} execution steps ({:.1}% fewer)",
                    p.fewer_steps.unwrap_or(0.0) * 100.0
                ),
                _ => "no episode completed by both".into(),
            };
            let _ = writeln!(
                md,
                "\n{} against {}: task completion p = {:.2e} (two-sided Fisher exact test, pooled); on the {} episodes both completed, {steps}.",
                p.kind, p.baseline, p.task_completion_p, p.both_completed
            );
        }
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::report::EpisodeEntry;

    fn entry(completed: bool, steps: u64) -> EpisodeEntry {
        EpisodeEntry {
            seed: 0,
            object: "long-box".into(),
            goal: "top-left".into(),
            completed,
            execution_steps: completed.then_some(steps),
            total_steps: steps,
            skills_completed: Vec::new(),
            skills_own_test: Vec::new(),
            segments_completed: Vec::new(),
            failure: None,
            plugin_fault: false,
            final_object: None,
            inferences: Vec::new(),
            handovers: Vec::new(),
            disturbance: None,
            start: None,
            rewinds: 0,
        }
    }

    fn report(policy: &str, seed: u64, done: &[bool], steps: u64) -> Report {
        let entries = done.iter().map(|&d| entry(d, steps)).collect();
        Report::from_entries(policy, "t", seed, entries, &Vec::new())
    }

    #[test]
    fn draws_and_seed_sets_pool_into_one_table() {
        let mut a = report("must (a)", 1, &[true, true, true, false], 400);
        a.baselines.push(report(
            "single-head (s)",
            1,
            &[true, false, false, false],
            500,
        ));
        let mut b = report("must (b)", 1, &[true, true, true, true], 300);
        b.baselines.push(report(
            "single-head (s)",
            1,
            &[false, true, false, false],
            600,
        ));
        let c = compare(&[a, b]);
        assert_eq!(c.models.len(), 3);
        let s = c
            .models
            .iter()
            .find(|m| m.model == "single-head (s)")
            .unwrap();
        assert_eq!((s.completed, s.episodes, s.seeds.len()), (2, 8, 2));
        let must = c.kinds.iter().find(|k| k.kind == "must").unwrap();
        assert_eq!((must.models, must.completed, must.episodes), (2, 7, 8));
        assert!((must.mean_of_models - 0.875).abs() < 1e-12);
        assert!((must.worst_model - 0.75).abs() < 1e-12);
        let p = &c.paired[0];
        // Episode 0 of the first report and episode 1 of the second: 400 vs 500, 300 vs 600.
        assert_eq!(p.both_completed, 2);
        assert!((p.fewer_steps.unwrap() - (1.0 - 350.0 / 550.0)).abs() < 1e-12);
        assert!((p.task_completion_p - fisher_two_sided(7, 8, 2, 8)).abs() < 1e-12);
        assert!(c.markdown().contains("| must | 2 | 7/8 |"));
    }
}
