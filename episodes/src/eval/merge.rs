//! Joining the shards of an evaluation (`eval --shard I/N`) into the report the whole run
//! writes: the entries in run order, every rate recomputed from them.

use std::path::{Path, PathBuf};

use super::{Comparison, Report, write_report};
use crate::fsutil::create_dir;
use crate::shard::{complete_set, parse_report};

/// The whole run's report from the folders of its shards, written to `out` with their
/// plots and animations beside it.
pub fn merge_folders(shards: &[PathBuf], out: &Path) -> anyhow::Result<Report> {
    let parts = shards
        .iter()
        .map(|d| Ok((parse_report::<Report>(d)?, d.display().to_string())))
        .collect::<anyhow::Result<Vec<_>>>()?;
    // A shard that stopped holds only the episodes it finished: the whole run's report
    // cannot be made of it until it is resumed.
    for (report, name) in &parts {
        if let Some(why) = &report.stopped {
            anyhow::bail!(
                "{name}: this shard stopped before its last episode ({why}); finish it with `eval --resume`, then merge"
            );
        }
    }
    let whole = merge_reports(&parts)?;
    create_dir(out)?;
    copy_plots(shards, out)?;
    write_report(&whole, out)?;
    Ok(whole)
}

/// The whole run's report from its shards' reports (`name` each, for errors).
pub fn merge_reports(parts: &[(Report, String)]) -> anyhow::Result<Report> {
    let shards = parts
        .iter()
        .map(|(r, name)| {
            let s = r.shard.ok_or_else(|| {
                anyhow::anyhow!(
                    "{name}: a whole run's report, not a shard's (`eval --shard I/N` makes shards)"
                )
            })?;
            Ok((s, name.clone()))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let order = complete_set(&shards)?;
    let (first, first_name) = &parts[order[0]];
    for &k in &order[1..] {
        let (r, name) = &parts[k];
        let same = [
            (r.policy == first.policy, "policy"),
            (r.task == first.task, "task"),
            (r.seed == first.seed, "seed"),
            (r.sequence == first.sequence, "skills"),
            (r.closed_loop == first.closed_loop, "closed-loop settings"),
            (r.camera_noise == first.camera_noise, "camera noise"),
            (r.baselines.len() == first.baselines.len(), "baselines"),
        ];
        if let Some((_, what)) = same.iter().find(|(ok, _)| !ok) {
            anyhow::bail!(
                "{name}: its {what} differ from {first_name}'s; shards of one run agree on everything but their episodes"
            );
        }
        for (b, fb) in r.baselines.iter().zip(&first.baselines) {
            if b.policy != fb.policy || b.closed_loop != fb.closed_loop {
                anyhow::bail!(
                    "{name}: baseline {} differs from {first_name}'s {}",
                    b.policy,
                    fb.policy
                );
            }
        }
    }
    let ordered: Vec<&Report> = order.iter().map(|&k| &parts[k].0).collect();
    let mut whole = join(&ordered);
    whole.baselines = (0..first.baselines.len())
        .map(|b| join(&ordered.iter().map(|r| &r.baselines[b]).collect::<Vec<_>>()))
        .collect();
    whole.comparisons = whole
        .baselines
        .iter()
        .map(|b| Comparison::new(&whole, b))
        .collect();
    Ok(whole)
}

/// One policy's entries of every shard, in order, as one report.
fn join(parts: &[&Report]) -> Report {
    let first = parts[0];
    let entries = parts
        .iter()
        .flat_map(|r| r.episode_results.iter().cloned())
        .collect();
    let mut whole = Report::from_entries(
        &first.policy,
        &first.task,
        first.seed,
        entries,
        &first.sequence,
    );
    whole.figures = parts
        .iter()
        .flat_map(|r| r.figures.iter().cloned())
        .collect();
    whole.closed_loop = first.closed_loop.clone();
    whole.device = first.device.clone();
    whole.camera_noise = first.camera_noise.clone();
    whole
}

/// The shards' progress plots and episode animations, named by episode number, side by
/// side in the merged report's folder.
fn copy_plots(shards: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    for sub in ["plots", "videos"] {
        for shard in shards {
            let Ok(entries) = std::fs::read_dir(shard.join(sub)) else {
                continue;
            };
            create_dir(&out.join(sub))?;
            for e in entries.flatten() {
                let to = out.join(sub).join(e.file_name());
                std::fs::copy(e.path(), &to).map_err(|err| {
                    anyhow::anyhow!("copying {} to {}: {err}", e.path().display(), to.display())
                })?;
            }
        }
    }
    Ok(())
}
