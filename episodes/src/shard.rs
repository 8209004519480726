//! `--shard I/N`: the I-th of N disjoint, contiguous parts of a run's episodes, so that a
//! cluster's engine (a Kubernetes Indexed Job, a SLURM array) runs one part per worker and
//! `must merge` puts the parts back together into what the unsharded run writes.

use std::ops::Range;
use std::path::Path;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Shard `index` of `count`, numbered from 0 like `JOB_COMPLETION_INDEX` and
/// `SLURM_ARRAY_TASK_ID` of an array `0-(N-1)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Shard {
    /// The whole run, as one shard.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// This shard's part of `n` items in run order: contiguous, so that the parts
    /// concatenated in index order are the unsharded run.
    pub fn range(self, n: usize) -> Range<usize> {
        let (i, c) = (self.index as usize, self.count as usize);
        n * i / c..n * (i + 1) / c
    }

    pub fn is_whole(self) -> bool {
        self.count == 1
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Shard, String> {
        let parsed = s.split_once('/').and_then(|(i, n)| {
            Some((i.trim().parse::<u32>().ok()?, n.trim().parse::<u32>().ok()?))
        });
        match parsed {
            Some((_, 0)) => Err(format!("`{s}`: the count of shards must be at least 1")),
            Some((index, count)) if index < count => Ok(Shard { index, count }),
            Some((index, count)) => Err(format!(
                "`{s}`: shard {index} of {count} does not exist (shards are numbered 0 to {})",
                count - 1
            )),
            None => Err(format!("`{s}`: expected I/N, e.g. 0/4")),
        }
    }
}

/// Check that `shards` (as read from the parts, in the order given) are each shard of one
/// run exactly once, and return them sorted by index with the parts' positions.
pub fn complete_set(shards: &[(Shard, String)]) -> anyhow::Result<Vec<usize>> {
    let Some((first, _)) = shards.first() else {
        anyhow::bail!("nothing to merge: give the shard folders");
    };
    let count = first.count;
    for (s, name) in shards {
        if s.count != count {
            anyhow::bail!(
                "{name}: shard {s} is of a run in {} shards, not {count}",
                s.count
            );
        }
        if s.index >= count {
            anyhow::bail!("{name}: shard {s} does not exist (shards are numbered from 0)");
        }
    }
    // Each index once, in index order: the part it is given by, or why not.
    let mut order = Vec::with_capacity(count as usize);
    for index in 0..count {
        let mut given = shards
            .iter()
            .enumerate()
            .filter(|(_, (s, _))| s.index == index);
        match (given.next(), given.next()) {
            (None, _) => anyhow::bail!("shard {index}/{count} is missing from the folders given"),
            (Some(_), Some((_, (s, name)))) => anyhow::bail!("{name}: shard {s} is given twice"),
            (Some((k, _)), None) => order.push(k),
        }
    }
    Ok(order)
}

/// The `report.json` of a shard's folder `dir`, as JSON.
pub fn read_report(dir: &Path) -> anyhow::Result<serde_json::Value> {
    let path = dir.join("report.json");
    if !path.exists() {
        anyhow::bail!(
            "{}: neither a dataset (dataset.json) nor a report (report.json)",
            dir.display()
        );
    }
    let text =
        std::fs::read_to_string(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// The `report.json` of a shard's folder `dir`, as a report of kind `T`.
pub fn parse_report<T: serde::de::DeserializeOwned>(dir: &Path) -> anyhow::Result<T> {
    let path = dir.join("report.json");
    serde_json::from_value(read_report(dir)?).map_err(|e| {
        anyhow::anyhow!(
            "{}: not a report of the same kind as the others: {e}",
            path.display()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_the_run_once_in_order() {
        for n in [0, 1, 7, 40, 41] {
            for count in 1..6 {
                let all: Vec<usize> = (0..count)
                    .flat_map(|index| Shard { index, count }.range(n))
                    .collect();
                assert_eq!(all, (0..n).collect::<Vec<_>>(), "{n} in {count}");
            }
        }
    }

    #[test]
    fn bad_shards_are_named() {
        assert_eq!("2/4".parse::<Shard>(), Ok(Shard { index: 2, count: 4 }));
        assert!(
            "4/4"
                .parse::<Shard>()
                .unwrap_err()
                .contains("numbered 0 to 3")
        );
        assert!("0/0".parse::<Shard>().unwrap_err().contains("at least 1"));
        assert!("a/b".parse::<Shard>().unwrap_err().contains("expected I/N"));
    }

    #[test]
    fn a_set_must_hold_every_shard_once() {
        let s = |index, count| (Shard { index, count }, format!("s{index}"));
        assert_eq!(complete_set(&[s(1, 2), s(0, 2)]).unwrap(), [1, 0]);
        let e = complete_set(&[s(0, 3), s(2, 3)]).unwrap_err().to_string();
        assert!(e.contains("shard 1/3 is missing"), "{e}");
        let e = complete_set(&[s(0, 2), s(0, 2)]).unwrap_err().to_string();
        assert!(e.contains("given twice"), "{e}");
        let e = complete_set(&[s(0, 2)]).unwrap_err().to_string();
        assert!(e.contains("shard 1/2 is missing"), "{e}");
        let e = complete_set(&[s(0, 2), s(1, 3)]).unwrap_err().to_string();
        assert!(e.contains("3 shards"), "{e}");
    }
}
