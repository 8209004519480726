//! A report as text: the paper-style table the terminal prints, and `report.md`.

use std::fmt::Write as _;

use super::report::{EpisodeEntry, Report, Summary, count};
use super::stats;

impl Report {
    /// The paper-style table: one row per group, completion per skill (and segment), then
    /// task completion and execution time.
    pub fn table(&self) -> String {
        let cols = self.completion_columns();
        let mut out = String::new();
        let width = cols.iter().map(|c| c.0.len()).max().unwrap_or(8).max(8);
        let _ = write!(out, "{:<14}", "");
        for (c, _) in &cols {
            let _ = write!(out, " {c:>width$}");
        }
        let _ = writeln!(
            out,
            " {:>width$} {:>9} {:>10}",
            "task", "95% CI", "exec steps"
        );
        let row = |label: &str, m: &Summary, out: &mut String| {
            let _ = write!(out, "{label:<14}");
            for (_, f) in &cols {
                let _ = write!(
                    out,
                    " {:>width$}",
                    format!("{}/{}", (f(m) * m.episodes as f64).round(), m.episodes)
                );
            }
            let exec = m
                .mean_execution_steps
                .map(|s| format!("{s:.0}"))
                .unwrap_or_else(|| "-".into());
            let [lo, hi] = stats::wilson(count(m.task_completion, m.episodes), m.episodes);
            let _ = writeln!(
                out,
                " {:>width$} {:>9} {:>10}",
                format!(
                    "{}/{}",
                    (m.task_completion * m.episodes as f64).round(),
                    m.episodes
                ),
                format!("{:.0}–{:.0}%", lo * 100.0, hi * 100.0),
                exec
            );
        };
        for (goal, m) in &self.per_goal {
            row(goal, m, &mut out);
        }
        if self.per_object.len() > 1 {
            let _ = writeln!(out);
            for (obj, m) in &self.per_object {
                row(obj, m, &mut out);
            }
        }
        row("all", &self.total(), &mut out);
        out
    }

    /// The report for people: the table and the failures.
    pub fn markdown(&self) -> String {
        let mut md = format!(
            "# Evaluation: {} on {}\n\npolicy `{}`, {} episodes, seed {}; task completion {} (Wilson 95% interval)\n\n```\n{}```\n",
            self.policy,
            self.task,
            self.policy,
            self.episodes,
            self.seed,
            stats::rate_words(self.task_completion, self.task_interval()),
            self.table()
        );
        if let Some(lp) = &self.closed_loop {
            let _ = writeln!(md, "\nA {}.", lp.describe());
        }
        let rewound: Vec<&EpisodeEntry> = self
            .episode_results
            .iter()
            .filter(|e| e.rewinds > 0)
            .collect();
        if !rewound.is_empty() {
            let _ = writeln!(
                md,
                "\nThe watchdog rewound the tool in {} episodes ({} rewinds); {} of them completed.",
                rewound.len(),
                rewound.iter().map(|e| e.rewinds).sum::<usize>(),
                rewound.iter().filter(|e| e.completed).count()
            );
        }
        md.push_str("\n## Rates with their Wilson 95% intervals\n\n| rate | successes | % | 95% interval |\n| --- | --- | --- | --- |\n");
        let mut rates: Vec<(String, f64)> = vec![("task".into(), self.task_completion)];
        for (name, segs) in &self.sequence {
            rates.push((name.clone(), self.skills[name]));
            if segs.len() > 1 {
                for s in segs {
                    let key = format!("{name}/{s}");
                    rates.push((key.clone(), self.segments[&key]));
                }
            }
        }
        for (name, rate) in rates {
            let k = count(rate, self.episodes);
            let [lo, hi] = stats::wilson(k, self.episodes);
            let _ = writeln!(
                md,
                "| {name} | {k}/{} | {:.1} | {:.1}–{:.1} |",
                self.episodes,
                rate * 100.0,
                lo * 100.0,
                hi * 100.0
            );
        }
        if let Some(d) = &self.disturbed {
            md.push_str(&d.markdown());
        }
        if !self.sequences.is_empty() {
            md.push_str(&super::sequences::markdown(&self.sequences));
        }
        for c in &self.comparisons {
            let _ = writeln!(
                md,
                "\nAgainst `{}` on the same episodes: task completion p = {:.3} (two-sided Fisher exact test).",
                c.baseline, c.task_completion_p
            );
            if let Some(p) = c.disturbed_p.get("all") {
                let _ = writeln!(md, "Disturbed episodes' completion: p = {p:.3}.");
            }
        }
        let failures: Vec<&EpisodeEntry> = self
            .episode_results
            .iter()
            .filter(|e| !e.completed)
            .collect();
        if !failures.is_empty() {
            md.push_str("\n## Failed episodes\n\n");
            for e in failures {
                let end = e
                    .final_object
                    .map(|f| format!(" ({f})"))
                    .unwrap_or_default();
                let _ = writeln!(
                    md,
                    "- seed {} ({}, {}): {}{end}",
                    e.seed,
                    e.object,
                    e.goal,
                    e.failure.as_deref().unwrap_or("did not finish")
                );
            }
        }
        md
    }
}
