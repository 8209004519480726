//! Joining the shards of a collection (`collect --shard I/N`) into the dataset the whole
//! run writes. Each shard labelled its episodes against the longest executions among its
//! own episodes; the whole run's longest execution of a skill is the longest over the
//! shards, so the merge relabels every episode against that, from the skill, segment and
//! contact steps the episode file keeps, with the same labeller. Every other tensor and
//! the episode order are kept as the shards wrote them.

use std::path::{Path, PathBuf};

use super::format::{Dataset, MANIFEST};
use crate::fsutil::{create_dir, publish_dir, write_atomic};
use crate::shard::complete_set;

/// Merge the shard datasets `parts` into `out` (which must not exist); returns the number
/// of episodes written.
pub fn merge(parts: &[PathBuf], out: &Path) -> anyhow::Result<usize> {
    if out.exists() {
        anyhow::bail!(
            "{} already exists; choose another --out or remove it",
            out.display()
        );
    }
    let sets: Vec<Dataset> = parts
        .iter()
        .map(|p| Dataset::open(p))
        .collect::<anyhow::Result<_>>()?;
    let shards = sets
        .iter()
        .map(|d| {
            let s = d.manifest.shard.ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: a whole dataset, not a shard (`collect --shard I/N` makes shards)",
                    d.dir.display()
                )
            })?;
            Ok((s, d.dir.display().to_string()))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let order = complete_set(&shards)?;
    let first = &sets[order[0]];
    for &k in &order[1..] {
        if let Some(field) = differing_field(&first.manifest, &sets[k].manifest)? {
            anyhow::bail!(
                "{}: its `{field}` differs from {}'s; shards of one run agree on everything but their episodes",
                sets[k].dir.display(),
                first.dir.display()
            );
        }
    }
    let mut manifest = first.manifest.clone();
    manifest.shard = None;
    manifest.episodes.clear();
    for (i, skill) in manifest.skills.iter_mut().enumerate() {
        skill.max_execution = order
            .iter()
            .map(|&k| sets[k].manifest.skills[i].max_execution)
            .max()
            .unwrap_or(0);
    }
    let max_execution: Vec<usize> = manifest.skills.iter().map(|s| s.max_execution).collect();
    let segments: Vec<usize> = manifest.skills.iter().map(|s| s.segments.len()).collect();
    let identity: Vec<u16> = (0..segments.len() as u16).collect();

    publish_dir(out, false, |partial| {
        create_dir(&partial.join("episodes"))?;
        for &k in &order {
            let set = &sets[k];
            for entry in &set.manifest.episodes {
                let labels = super::join::Relabel {
                    // The skills are the shards' own: each keeps its index.
                    remap: &identity,
                    sequence: entry.sequence.as_deref().unwrap_or(&manifest.sequence),
                    segments: &segments,
                    max_execution: &max_execution,
                };
                let index = manifest.episodes.len();
                let copied = super::join::copy_episode(partial, index, &set.dir, entry, labels)?;
                manifest.episodes.push(copied);
            }
        }
        write_atomic(
            &partial.join(MANIFEST),
            serde_json::to_string_pretty(&manifest)?.as_bytes(),
        )
    })?;
    Ok(manifest.episodes.len())
}

/// The first manifest field, other than the episodes, the shard and the longest
/// executions, in which two shards differ.
fn differing_field(a: &super::Manifest, b: &super::Manifest) -> anyhow::Result<Option<String>> {
    let strip = |m: &super::Manifest| -> anyhow::Result<serde_json::Value> {
        let mut m = m.clone();
        m.episodes.clear();
        m.shard = None;
        m.skills.iter_mut().for_each(|s| s.max_execution = 0);
        Ok(serde_json::to_value(m)?)
    };
    let (a, b) = (strip(a)?, strip(b)?);
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        return Ok(None);
    };
    Ok(a.iter()
        .find(|(k, v)| b.get(*k) != Some(v))
        .map(|(k, _)| k.clone()))
}
