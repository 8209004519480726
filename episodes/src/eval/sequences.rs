//! The report's `sequences`, for a task demonstrated in several (paper Table IV): per start
//! region, per ordering that ran (its skills joined by `>`), the episodes and those
//! completed. The paper's question is whether the policy takes every demonstrated
//! ordering (no mode collapse) and completes each; these counts answer both.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::EpisodeEntry;
use super::stats;

/// The ordering of an episode in which no skill was chosen before the tool first touched
/// the object: a policy without a selector (the single head), whose ordering is not known.
pub const NO_ORDERING: &str = "none";

/// One ordering's episodes from one region.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct OrderingTally {
    pub episodes: usize,
    pub completed: usize,
    /// Wilson 95% interval of `completed / episodes`.
    pub interval: [f64; 2],
}

/// Region → ordering → tally.
pub type Sequences = BTreeMap<String, BTreeMap<String, OrderingTally>>;

/// The tallies of `entries`; empty for a task of one sequence.
pub fn of(entries: &[EpisodeEntry]) -> Sequences {
    let mut counts: BTreeMap<String, BTreeMap<String, (usize, usize)>> = BTreeMap::new();
    for e in entries {
        let Some(start) = &e.start else { continue };
        let ordering = if start.ordering.is_empty() {
            NO_ORDERING.to_string()
        } else {
            start.ordering_name()
        };
        let c = counts
            .entry(start.region.clone())
            .or_default()
            .entry(ordering)
            .or_default();
        c.0 += 1;
        c.1 += e.completed as usize;
    }
    counts
        .into_iter()
        .map(|(region, orderings)| {
            let tallies = orderings
                .into_iter()
                .map(|(o, (n, k))| {
                    let t = OrderingTally {
                        episodes: n,
                        completed: k,
                        interval: stats::wilson(k, n),
                    };
                    (o, t)
                })
                .collect();
            (region, tallies)
        })
        .collect()
}

/// The sequences' table as markdown rows: region, ordering, its share of the region's
/// episodes, completed (with the interval).
pub fn markdown(sequences: &Sequences) -> String {
    let mut md = String::from(
        "\n## Sequences by start region\n\n| region | ordering | episodes (share) | completed | 95% interval |\n| --- | --- | --- | --- | --- |\n",
    );
    for (region, orderings) in sequences {
        let total: usize = orderings.values().map(|t| t.episodes).sum();
        for (ordering, t) in orderings {
            let _ = writeln!(
                md,
                "| {region} | {ordering} | {} ({:.0}%) | {}/{} | {:.0}–{:.0}% |",
                t.episodes,
                100.0 * t.episodes as f64 / total.max(1) as f64,
                t.completed,
                t.episodes,
                t.interval[0] * 100.0,
                t.interval[1] * 100.0
            );
        }
    }
    md
}
