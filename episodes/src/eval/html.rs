//! `report.html`: the evaluation for a person to look at, from the file system with no
//! server or network. The paper-style table per goal and per object with every policy of
//! the run side by side, the failed episodes with where the object ended, and the first
//! episodes' progress plots and animations (files beside the page, by relative path).

use std::fmt::Write as _;

use super::report::{Report, Summary};

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}\
table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}\
th{background:#f0f0f0}td.l,th.l{text-align:left}tr.all td{font-weight:bold}\
img.anim{width:732px;image-rendering:pixelated}.fig{display:inline-block;margin:0 1em 1em 0;vertical-align:top}.fig p{margin:.2em 0;font-size:90%}\
code{background:#f4f4f4;padding:0 3px}li{margin:.2em 0}";

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// One table: a row per group, for each column a cell per policy.
fn table(policies: &[&Report], groups: &dyn Fn(&Report) -> Vec<(String, Summary)>) -> String {
    let mut cols = policies[0].completion_columns();
    cols.push(("task".into(), Box::new(|m: &Summary| m.task_completion)));
    let mut t = String::from("<table><tr><th class=l rowspan=2></th>");
    for (c, _) in &cols {
        let _ = write!(t, "<th colspan={}>{}</th>", policies.len(), esc(c));
    }
    let _ = write!(t, "<th colspan={}>exec steps</th></tr><tr>", policies.len());
    for _ in 0..=cols.len() {
        for p in policies {
            let _ = write!(t, "<th>{}</th>", esc(short(&p.policy)));
        }
    }
    t.push_str("</tr>");
    let per: Vec<Vec<(String, Summary)>> = policies.iter().map(|p| groups(p)).collect();
    for (row, (label, _)) in per[0].iter().enumerate() {
        let class = if label == "all" { " class=all" } else { "" };
        let _ = write!(t, "<tr{class}><td class=l>{}</td>", esc(label));
        for (_, f) in &cols {
            for p in &per {
                let m = &p[row].1;
                let k = (f(m) * m.episodes as f64).round() as usize;
                let [lo, hi] = super::stats::wilson(k, m.episodes);
                let _ = write!(
                    t,
                    "<td title=\"Wilson 95% interval\">{k}/{} <small>{:.0}–{:.0}%</small></td>",
                    m.episodes,
                    lo * 100.0,
                    hi * 100.0
                );
            }
        }
        for p in &per {
            let exec = p[row]
                .1
                .mean_execution_steps
                .map(|s| format!("{s:.0}"))
                .unwrap_or_else(|| "–".into());
            let _ = write!(t, "<td>{exec}</td>");
        }
        t.push_str("</tr>");
    }
    t.push_str("</table>");
    t
}

/// "must (models/default)" → "must".
fn short(policy: &str) -> &str {
    policy.split(" (").next().unwrap_or(policy)
}

/// The page for `report` (its baselines beside it).
pub fn html(report: &Report) -> String {
    let policies: Vec<&Report> = std::iter::once(report).chain(&report.baselines).collect();
    let mut h = format!(
        "<!doctype html><html lang=en><head><meta charset=utf-8><title>must eval: {} on {}</title><style>{STYLE}</style></head><body>",
        esc(short(&report.policy)),
        esc(&report.task)
    );
    let _ = write!(
        h,
        "<h1>{} on {}</h1><p>{} episodes, seed {}",
        esc(&report.policy),
        esc(&report.task),
        report.episodes,
        report.seed
    );
    if let Some(d) = &report.device {
        let _ = write!(h, ", on {}", esc(d));
    }
    h.push_str(".</p><ul>");
    for p in &policies {
        let _ = write!(
            h,
            "<li><b>{}</b>: task completion {} (Wilson 95% interval)",
            esc(&p.policy),
            super::stats::rate_words(p.task_completion, p.task_interval())
        );
        if let Some(lp) = &p.closed_loop {
            let _ = write!(h, "; a {}", esc(&lp.describe()));
        }
        h.push_str("</li>");
    }
    h.push_str("</ul><h2>Completion per goal</h2>");
    h.push_str(&table(&policies, &|r| {
        let mut rows: Vec<(String, Summary)> = r
            .per_goal
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        rows.push(("all".into(), r.total()));
        rows
    }));
    h.push_str("<h2>Completion per object</h2>");
    h.push_str(&table(&policies, &|r| {
        r.per_object
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }));
    comparisons(&mut h, report);
    disturbed(&mut h, &policies);
    sequences(&mut h, &policies);
    failed(&mut h, &policies);
    figures(&mut h, &policies);
    h.push_str("<p>The same figures are in <a href=\"report.json\">report.json</a> and <a href=\"report.md\">report.md</a>.</p></body></html>\n");
    h
}

/// The tests of `report` against each of its baselines, and the speed of the first.
fn comparisons(h: &mut String, report: &Report) {
    for c in &report.comparisons {
        let _ = write!(
            h,
            "<p>Against {}: task completion p = {:.3} (two-sided Fisher exact test on the same episodes)",
            esc(short(&c.baseline)),
            c.task_completion_p
        );
        let skills: Vec<String> = c
            .skills_p
            .iter()
            .map(|(k, p)| format!("{} {p:.3}", esc(k)))
            .collect();
        if !skills.is_empty() {
            let _ = write!(h, "; per skill: {}", skills.join(", "));
        }
        h.push_str(".</p>");
    }
    if let Some(c) = report.comparisons.first()
        && let (Some(a), Some(b), Some(s)) = (
            c.mean_execution_steps,
            c.baseline_mean_execution_steps,
            c.speedup,
        )
    {
        let _ = write!(
            h,
            "<p>On the {} episodes both completed: {a:.0} against {b:.0} execution steps ({} than {}).</p>",
            c.both_completed,
            super::Comparison::speed_words(s),
            esc(short(&c.baseline))
        );
    }
}

/// The disturbed episodes' table, where any policy was disturbed.
fn disturbed(h: &mut String, policies: &[&Report]) {
    if policies.iter().any(|p| p.disturbed.is_some()) {
        h.push_str("<h2>Disturbed episodes</h2><table><tr><th>policy</th><th>kind (skill called on)</th><th>drawn</th><th>disturbed</th><th>completed</th><th>95% interval</th><th>ProGSS redid (skipped) it</th></tr>");
        for p in policies {
            if let Some(d) = &p.disturbed {
                for (kind, t) in d.rows() {
                    let _ = write!(
                        h,
                        "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.0}–{:.0}%</td><td>{}</td></tr>",
                        esc(short(&p.policy)),
                        esc(&kind),
                        t.drawn,
                        t.episodes,
                        t.completed,
                        t.interval[0] * 100.0,
                        t.interval[1] * 100.0,
                        t.responded.map_or("–".to_string(), |r| r.to_string())
                    );
                }
            }
        }
        h.push_str("</table>");
    }
}

/// The orderings that ran by start region, where the task has several sequences.
fn sequences(h: &mut String, policies: &[&Report]) {
    if policies.iter().all(|p| p.sequences.is_empty()) {
        return;
    }
    h.push_str("<h2>Sequences by start region</h2><table><tr><th>policy</th><th>region</th><th>ordering</th><th>episodes</th><th>completed</th><th>95% interval</th></tr>");
    for p in policies {
        for (region, orderings) in &p.sequences {
            for (ordering, t) in orderings {
                let _ = write!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.0}–{:.0}%</td></tr>",
                    esc(short(&p.policy)),
                    esc(region),
                    esc(ordering),
                    t.episodes,
                    t.completed,
                    t.interval[0] * 100.0,
                    t.interval[1] * 100.0
                );
            }
        }
    }
    h.push_str("</table>");
}

/// Each policy's failed episodes, with why they failed.
fn failed(h: &mut String, policies: &[&Report]) {
    h.push_str("<h2>Failed episodes</h2>");
    for p in policies {
        let failed: Vec<(usize, &super::EpisodeEntry)> = p
            .episode_results
            .iter()
            .enumerate()
            .filter(|(_, e)| !e.completed)
            .collect();
        let _ = write!(
            h,
            "<h3>{} ({} failed)</h3><ul>",
            esc(&p.policy),
            failed.len()
        );
        for (i, e) in failed {
            let end = e.final_object.map(|f| format!("; {f}")).unwrap_or_default();
            let _ = write!(
                h,
                "<li>episode {i}, seed <code>{}</code> ({}, {}): {}{}</li>",
                e.seed,
                esc(&e.object),
                esc(&e.goal),
                esc(e.failure.as_deref().unwrap_or("did not finish")),
                esc(&end)
            );
        }
        h.push_str("</ul>");
    }
}

/// The animations and progress plots of each policy that has any.
fn figures(h: &mut String, policies: &[&Report]) {
    let figured: Vec<&Report> = policies
        .iter()
        .copied()
        .filter(|p| !p.figures.is_empty())
        .collect();
    if !figured.is_empty() {
        h.push_str("<h2>Episodes</h2><p>Animations: both cameras at every inference (pick tote left, pack tote right; brightness is height, orange the object, blue the tool), with the skill ProGSS chose and each ρ against its θ (the white mark). Plots: ρ over the episode and the chosen skill below.</p>");
        for p in figured {
            let _ = write!(h, "<h3>{}</h3>", esc(&p.policy));
            for f in &p.figures {
                let Some(e) = p.episode_results.iter().find(|e| e.seed == f.seed) else {
                    continue;
                };
                let verdict = if e.completed { "completed" } else { "failed" };
                let what = match f.frames {
                    Some(n) => format!("{n} frames"),
                    None => "progress".into(),
                };
                let _ = write!(
                    h,
                    "<div class=fig><img{} src=\"{}\" alt=\"episode {}\"><p>episode {}, {} {}, {verdict} ({what})</p></div>",
                    if f.frames.is_some() {
                        " class=anim"
                    } else {
                        ""
                    },
                    esc(&f.file),
                    f.episode,
                    f.episode,
                    esc(&e.object),
                    esc(&e.goal)
                );
            }
        }
    }
}
