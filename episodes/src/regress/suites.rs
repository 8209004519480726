//! The suites one `regress` run checks every model on: each skill alone, from its sampler
//! and from recorded hand-overs, and the episodes of each as the models run them.

use std::collections::BTreeMap;

use super::report::SkillVerdict;
use crate::episode::LoadedModel;
use crate::episode::{LoopSettings, bind};
use crate::eval::log::{EpisodeLog, Logged};
use crate::eval::{EpisodeEntry, PlannedEpisode, progress_bar};
use crate::task::Task;

/// The episodes of a skill's suite: goals in turn, seeds derived from the run's seed.
pub(super) fn suite(
    task: &Task,
    object: &crate::cell::ObjectKind,
    n: u32,
    seed: u64,
) -> Vec<PlannedEpisode> {
    (0..n as u64)
        .map(|i| {
            let goal = task.goals[i as usize % task.goals.len()];
            PlannedEpisode {
                seed: crate::eval::episode_seed(
                    seed,
                    object.name(),
                    goal,
                    i / task.goals.len() as u64,
                ),
                object: object.clone(),
                goal,
                scene: None,
                disturbance: None,
            }
        })
        .collect()
}

/// What every model of one `regress` run is checked on: the same suites, episodes and
/// closed-loop settings.
#[derive(Clone)]
pub(super) struct Suites<'a> {
    /// Each skill, its plugin and its episodes: sampled, then `starts`' replays.
    pub(super) suites: &'a [(&'a String, &'a crate::plugins::Plugin, u32)],
    pub(super) starts: &'a BTreeMap<String, Vec<PlannedEpisode>>,
    pub(super) part: std::ops::Range<usize>,
    pub(super) registry: &'a crate::plugins::Registry,
    pub(super) object: &'a crate::cell::ObjectKind,
    pub(super) seed: u64,
    pub(super) camera: crate::cell::CameraNoise,
    pub(super) batch: usize,
    pub(super) settings: &'a LoopSettings,
}

impl Suites<'_> {
    /// Run `model`'s heads through every suite's part of this run (the episodes `log`
    /// holds are kept): each skill's verdict, and the episodes lost to plugin faults.
    pub(super) fn run(
        &self,
        model: &LoadedModel,
        dir: &std::path::Path,
        log: Option<&EpisodeLog>,
    ) -> anyhow::Result<(BTreeMap<String, SkillVerdict>, usize)> {
        let mut faults = 0;
        let mut verdicts = BTreeMap::new();
        let mut offset = 0usize;
        for &(name, plugin, n) in self.suites {
            // This suite's episodes within the shard's part of the run.
            let within = |i: usize| i.clamp(offset, offset + n as usize) - offset;
            let mine = within(self.part.start)..within(self.part.end);
            offset += n as usize;
            let floor = plugin.descriptor.regression;
            let task = Task::solo(plugin);
            let sequence = vec![plugin];
            let policy = bind(
                model,
                dir,
                &sequence,
                &self.registry.plugins,
                self.settings.clone(),
            )?;
            let replays = self.starts.get(name.as_str()).map_or(&[][..], |r| &r[..]);
            let sampled = n - replays.len() as u32;
            let mut planned = suite(&task, self.object, sampled, self.seed);
            planned.extend(replays.iter().cloned());
            let first = offset - n as usize;
            let mut entries: BTreeMap<usize, EpisodeEntry> = BTreeMap::new();
            let mut pending = Vec::new();
            for i in mine.clone() {
                match log.and_then(|l| l.done().get(&(first + i))) {
                    Some(l) => {
                        entries.insert(i, l.entry.clone());
                    }
                    None => pending.push(i),
                }
            }
            let bar = progress_bar(
                pending.len() as u64,
                &format!("regress {name} ({})", dir.display()),
            );
            let names = crate::eval::segment_names(&sequence);
            crate::eval::run_model_episodes(
                &sequence,
                &policy,
                &task,
                &planned,
                &pending,
                self.camera,
                0,
                self.batch,
                |i, o, _, _| {
                    let entry = EpisodeEntry::of(&o, Vec::new(), &names);
                    if let Some(log) = log {
                        log.append(&Logged {
                            index: first + i,
                            entry: entry.clone(),
                            frames: None,
                        })?;
                    }
                    entries.insert(i, entry);
                    bar.inc(1);
                    Ok(())
                },
            )?;
            bar.finish_and_clear();
            let episodes = entries.len();
            faults += entries.values().filter(|e| e.plugin_fault).count();
            let successes = entries.values().filter(|e| e.completed).count() as u32;
            let replayed = |i: &usize| *i >= sampled as usize;
            let failures = entries
                .iter()
                .filter(|(_, e)| !e.completed)
                .map(|(i, e)| {
                    format!(
                        "seed {}{}: {}",
                        e.seed,
                        if replayed(i) { " (hand-over)" } else { "" },
                        e.failure.as_deref().unwrap_or("did not finish")
                    )
                })
                .collect();
            let handover_episodes = entries.keys().filter(|i| replayed(i)).count() as u32;
            let handover_successes = entries
                .iter()
                .filter(|(i, e)| replayed(i) && e.completed)
                .count() as u32;
            verdicts.insert(
                name.clone(),
                SkillVerdict::new(episodes as u32, successes, floor.min_success, failures)
                    .with_handovers(handover_episodes, handover_successes),
            );
        }
        Ok((verdicts, faults))
    }
}

/// `--against`: the old model must be of the same backbone and have every checked skill.
pub(super) fn check_against(
    model: &LoadedModel,
    dir: &std::path::Path,
    old: &LoadedModel,
    old_dir: &std::path::Path,
    suites: &[(&String, &crate::plugins::Plugin, u32)],
) -> anyhow::Result<()> {
    if old.kind != engine::PolicyKind::Must {
        anyhow::bail!(
            "--against {}: a {} model has no per-skill heads to compare",
            old_dir.display(),
            old.kind.name()
        );
    }
    let (file, old_file) = (&model.file, &old.file);
    if old_file.backbone_fingerprint != file.backbone_fingerprint || old.config != model.config {
        anyhow::bail!(
            "--against {}: another backbone than {}'s (fingerprint {} against {}); --against compares a model with the one it was expanded or fine-tuned from",
            old_dir.display(),
            dir.display(),
            old_file.backbone_fingerprint,
            file.backbone_fingerprint
        );
    }
    // A skill added since (by `expand`) has nothing to be compared with; a model that
    // shares no checked skill is not an earlier version of this one.
    let missing: Vec<&str> = suites
        .iter()
        .filter(|(name, _, _)| old.head_index(name).is_none())
        .map(|(name, _, _)| name.as_str())
        .collect();
    if missing.len() == suites.len() {
        anyhow::bail!(
            "--against {}: it has no head for {}",
            old_dir.display(),
            missing
                .iter()
                .map(|s| format!("`{s}`"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    for name in missing {
        eprintln!(
            "--against {}: no head for `{name}` (added since); it is held to its floor alone",
            old_dir.display()
        );
    }
    Ok(())
}
