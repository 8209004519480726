//! What an evaluation reports of a learned model: the closed-loop settings it ran with,
//! and its progress plots.

use std::path::Path;

use engine::PolicyKind;

use super::ClosedLoop;
use crate::episode::{Inference, ModelPolicy};
use crate::plot::{LinePlot, PALETTE};
use crate::plugins::Plugin;

/// The closed-loop settings `policy` runs with, for its report: for MuST also the
/// hysteresis and the θ ProGSS uses per skill of `sequence` (a single head has no selector).
pub fn closed_loop(policy: &ModelPolicy, sequence: &[&Plugin]) -> ClosedLoop {
    let must = policy.model.kind == PolicyKind::Must;
    ClosedLoop {
        goal_mode: policy.goal_mode,
        infer_every: policy.infer_every,
        open_loop: policy.open_loop,
        rewind_after: policy.rewind_after,
        redo_after: (must && policy.selector.redo_after() > 1)
            .then(|| policy.selector.redo_after()),
        ensemble: policy.ensemble,
        hysteresis: must.then(|| policy.selector.hysteresis()),
        skill_hysteresis: if must {
            sequence
                .iter()
                .map(|p| p.name().to_string())
                .zip(policy.selector.margins().iter().copied())
                .filter(|&(_, m)| m > policy.selector.hysteresis())
                .collect()
        } else {
            Default::default()
        },
        thresholds: if must {
            sequence
                .iter()
                .map(|p| p.name().to_string())
                .zip(policy.selector.thresholds().iter().copied())
                .collect()
        } else {
            Default::default()
        },
    }
}

/// One progress plot: each skill's ρ over the episode (a line per skill) and, below, which
/// skill ProGSS chose at each inference (a strip in that skill's colour).
pub fn progress_plot(
    log: &[Inference],
    skills: &[String],
    total_steps: u64,
    title: &str,
    disturbed: Option<&crate::episode::Disturbed>,
    path: &Path,
) -> anyhow::Result<()> {
    let mut plot = LinePlot::new(
        title,
        "step",
        "progress ρ",
        0.0..total_steps.max(1) as f64,
        0.0..1.05,
    );
    for (k, name) in skills.iter().enumerate() {
        let pts: Vec<(f64, f64)> = log
            .iter()
            .filter_map(|i| i.progress.get(k).map(|&r| (i.step as f64, r as f64)))
            .collect();
        plot.series(name, pts, PALETTE[k % PALETTE.len()]);
    }
    for (i, inf) in log.iter().enumerate() {
        let end = log.get(i + 1).map_or(total_steps, |n| n.step) as f64;
        if let Some(k) = inf
            .chosen
            .as_ref()
            .and_then(|s| skills.iter().position(|n| n == s))
        {
            plot.spans
                .push((inf.step as f64, end, PALETTE[k % PALETTE.len()]));
        }
    }
    plot.spans_label = "skill chosen by ProGSS".into();
    if let Some((d, step)) = disturbed.and_then(|d| Some((d, d.step?))) {
        plot.marks.push((step as f64, d.kind.name().to_string()));
    }
    plot.save(path, 800, 360)
}
