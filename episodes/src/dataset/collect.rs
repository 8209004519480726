//! Recording expert demonstrations into a dataset, with progress labels.
//!
//! Labels need `M`, the longest execution of each skill over all demonstrations, so the
//! episodes are recorded first, then labelled and written. The dataset is built in a
//! temporary sibling folder and renamed into place at the end: an interrupted run leaves
//! no half-written dataset behind.

use std::collections::HashMap;
use std::path::Path;

use skill_api::Corner;

use super::format::{EpisodeEntry, MANIFEST, Manifest, SkillEntry, encode_episode};
use super::labels::{EpisodeTrace, execution_lengths, progress};
use crate::cell::{CELL_VERSION, ObjectKind};
use crate::episode::episode_seed;
use crate::episode::{DisturbKind, EpisodeSpec, Outcome, Perturbation, Recording, run_expert};
use crate::fsutil::{create_dir, write_atomic};
use crate::plugins::Plugin;
use crate::shard::Shard;
use crate::task::Task;
use crate::task::instruction;

/// What a collection run did.
#[derive(Debug)]
pub struct Collected {
    pub kept: usize,
    /// World-change redos written besides the kept episodes.
    pub redos: usize,
    /// Disturbed runs written besides them (`--disturb`).
    pub disturbed: usize,
    pub failed: Vec<Outcome>,
    pub steps: usize,
}

impl Collected {
    /// What the run did, for the terminal: the episodes kept of the `planned` ones of
    /// `shard`, the redos and disturbed runs, the steps, where they went, and each episode
    /// dropped and why.
    pub fn summary(&self, planned: usize, shard: Shard, out: &Path) -> String {
        let mut text = format!(
            "kept {} of {planned} episodes{}, {} redos and {} disturbed runs ({} steps) in {}\n",
            self.kept,
            if shard.is_whole() {
                String::new()
            } else {
                format!(" (shard {shard})")
            },
            self.redos,
            self.disturbed,
            self.steps,
            out.display()
        );
        for f in &self.failed {
            text += &format!(
                "  dropped seed {} ({}, {}): {}\n",
                f.seed,
                f.object,
                f.goal.name(),
                f.failure.as_deref().unwrap_or("did not finish")
            );
        }
        text
    }
}

struct Slot {
    seed: u64,
    object: ObjectKind,
    goal: Corner,
}

/// Episode `i` cycles through objects, then goals.
fn slots(task: &Task, objects: &[ObjectKind], episodes: u64, seed: u64) -> Vec<Slot> {
    (0..episodes)
        .map(|i| {
            let object = objects[i as usize % objects.len()].clone();
            let goal = task.goals[(i as usize / objects.len()) % task.goals.len()];
            Slot {
                seed: episode_seed(seed, object.name(), goal, i),
                object,
                goal,
            }
        })
        .collect()
}

/// What to record.
#[derive(Clone, Debug)]
pub struct CollectPlan {
    pub episodes: u64,
    pub seed: u64,
    /// Render the cameras every this many steps.
    pub obs_stride: u64,
    pub perturbation: Perturbation,
    /// Chance that a kept episode is followed by a world-change redo of its last skill,
    /// written as an episode of its own.
    pub redo: f32,
    /// Episodes whose disturbed run is recorded besides their own (`--disturb`).
    pub disturbances: crate::episode::Disturbances,
    /// The part of the run's episodes to record (`--shard`).
    pub shard: Shard,
    /// What the cameras do to the recorded images (`--camera-noise`).
    pub camera: crate::cell::CameraNoise,
}

/// One slot's expert episode, its recording, and its disturbed run's when one was drawn and
/// completed.
type Run = (Outcome, Recording, Option<(DisturbKind, Recording)>);

/// What a recording is besides a kept episode.
#[derive(Clone, Copy, PartialEq)]
enum Extra {
    None,
    Redo,
    Disturbed(DisturbKind),
}

/// Record `plan`'s expert episodes of `task` (with `sequence`'s plugins, over `objects`),
/// label them and write them to the dataset folder `out`, which appears whole or not at
/// all; `progress_tick` after each episode.
pub fn collect(
    sequence: &[&Plugin],
    task: &Task,
    objects: &[ObjectKind],
    plan: CollectPlan,
    out: &Path,
    progress_tick: impl Fn() + Sync,
) -> anyhow::Result<Collected> {
    if out.exists() {
        anyhow::bail!(
            "{} already exists; choose another --out or remove it",
            out.display()
        );
    }
    let runs = record(sequence, task, objects, &plan, progress_tick);
    let (good, bad): (Vec<_>, Vec<_>) = runs.into_iter().partition(|(o, _, _)| o.completed);
    if good.is_empty() && plan.shard.is_whole() {
        anyhow::bail!(
            "no expert episode succeeded, so there is nothing to write to {}",
            out.display()
        );
    }
    // Each kept episode, then the redo that followed it and its disturbed run, if any.
    let good: Vec<(&Outcome, &Recording, Extra)> = good
        .iter()
        .flat_map(|(o, r, disturbed)| {
            std::iter::once((o, r, Extra::None))
                .chain(r.redo.as_deref().map(|d| (o, d, Extra::Redo)))
                .chain(
                    disturbed
                        .as_ref()
                        .map(|(k, d)| (o, d, Extra::Disturbed(*k))),
                )
        })
        .collect();
    let labelling = Labelling::of(sequence, &good);
    let manifest = manifest(task, sequence, &plan, &labelling.max_execution);
    let steps = write(out, task, &good, &labelling, manifest)?;
    let count = |f: fn(&Extra) -> bool| good.iter().filter(|(_, _, e)| f(e)).count();
    Ok(Collected {
        kept: count(|e| *e == Extra::None),
        redos: count(|e| *e == Extra::Redo),
        disturbed: count(|e| matches!(e, Extra::Disturbed(_))),
        failed: bad.into_iter().map(|(o, _, _)| o).collect(),
        steps,
    })
}

/// This shard's episodes of `plan`, run by the experts on every core: each one's outcome,
/// its recording, and its disturbed run's where one was drawn and completed.
fn record(
    sequence: &[&Plugin],
    task: &Task,
    objects: &[ObjectKind],
    plan: &CollectPlan,
    progress_tick: impl Fn() + Sync,
) -> Vec<Run> {
    let mut slots = slots(task, objects, plan.episodes, plan.seed);
    let part = plan.shard.range(slots.len());
    slots.truncate(part.end);
    slots.drain(..part.start);
    crate::parallel::map(
        &slots,
        crate::parallel::cores(),
        |slot| {
            let spec = EpisodeSpec {
                seed: slot.seed,
                object: &slot.object.spec,
                goal: slot.goal,
                step_limit: task.step_limit,
                hold_steps: task.hold_steps,
                obs_stride: plan.obs_stride,
                perturbation: plan.perturbation,
                redo: plan.redo,
                camera: plan.camera,
                scene: None,
                disturbance: None,
                finish: &task.finish,
                region: crate::episode::RegionStart::draw(task, slot.seed),
            };
            let mut rec = Recording::default();
            let outcome = run_expert(sequence, &spec, Some(&mut rec));
            // The same episode again, disturbed, recorded from the disturbance on.
            let disturbed = plan.disturbances.draw(slot.seed).and_then(|d| {
                let spec = EpisodeSpec {
                    disturbance: Some(d),
                    redo: 0.0,
                    ..spec.clone()
                };
                let mut rec = Recording::default();
                let o = run_expert(sequence, &spec, Some(&mut rec));
                let done = o.disturbance.is_some_and(|d| d.step.is_some());
                (o.completed && done).then_some((d.kind, rec))
            });
            (outcome, rec, disturbed)
        },
        progress_tick,
    )
}

/// What the progress labels of the recordings are computed from: each one's skill,
/// segment and contact per step, and per skill its segments and its longest execution
/// over all of them (`M`).
struct Labelling {
    /// The dataset's skills: the task's sequence, in order.
    sequence_ids: Vec<u16>,
    traces: Vec<(Vec<u16>, Vec<u16>, Vec<bool>)>,
    /// Per recording: the order its skills ran in, where not the task's.
    orderings: Vec<Option<Vec<u16>>>,
    segments: Vec<usize>,
    max_execution: Vec<usize>,
}

impl Labelling {
    fn of(sequence: &[&Plugin], recordings: &[(&Outcome, &Recording, Extra)]) -> Labelling {
        let sequence_ids: Vec<u16> = (0..sequence.len() as u16).collect();
        let traces: Vec<(Vec<u16>, Vec<u16>, Vec<bool>)> = recordings
            .iter()
            .map(|(_, r, _)| {
                (
                    r.steps.iter().map(|s| s.skill).collect(),
                    r.steps.iter().map(|s| s.segment).collect(),
                    r.steps.iter().map(|s| s.contact).collect(),
                )
            })
            .collect();
        let mut labelling = Labelling {
            sequence_ids,
            traces,
            orderings: recordings
                .iter()
                .map(|(_, r, _)| r.ordering.clone())
                .collect(),
            segments: sequence
                .iter()
                .map(|p| p.descriptor.segments.len())
                .collect(),
            max_execution: vec![0usize; sequence.len()],
        };
        for i in 0..labelling.traces.len() {
            for (s, len) in execution_lengths(&labelling.trace(i)) {
                let m = &mut labelling.max_execution[s as usize];
                *m = (*m).max(len);
            }
        }
        labelling
    }

    /// Recording `i`'s trace.
    fn trace(&self, i: usize) -> EpisodeTrace<'_> {
        let t = &self.traces[i];
        EpisodeTrace {
            skill: &t.0,
            segment: &t.1,
            contact: &t.2,
            sequence: self.orderings[i].as_deref().unwrap_or(&self.sequence_ids),
        }
    }

    /// Recording `i`'s progress labels.
    fn labels(&self, i: usize) -> Vec<Vec<f32>> {
        progress(
            &self.trace(i),
            self.sequence_ids.len(),
            &self.segments,
            &self.max_execution,
        )
    }
}

/// The manifest of `plan`'s dataset of `task`, its episodes still to add.
fn manifest(
    task: &Task,
    sequence: &[&Plugin],
    plan: &CollectPlan,
    max_execution: &[usize],
) -> Manifest {
    let skills = sequence
        .iter()
        .zip(max_execution)
        .map(|(p, &m)| SkillEntry {
            name: p.name().to_string(),
            version: p.version().to_string(),
            segments: p.segments(),
            max_execution: m,
        })
        .collect();
    let mut manifest = Manifest::new(
        &task.name,
        plan.seed,
        skills,
        (0..sequence.len() as u16).collect(),
        plan.obs_stride,
        plan.perturbation,
    );
    manifest.shard = (!plan.shard.is_whole()).then_some(plan.shard);
    manifest.camera_noise = plan.camera;
    manifest
}

/// Write the labelled `recordings` and `manifest` (with their entries) as the dataset
/// folder `out`, whole or not at all; the steps written.
fn write(
    out: &Path,
    task: &Task,
    recordings: &[(&Outcome, &Recording, Extra)],
    labelling: &Labelling,
    mut manifest: Manifest,
) -> anyhow::Result<usize> {
    let mut steps = 0;
    crate::fsutil::publish_dir(out, false, |partial| {
        create_dir(&partial.join("episodes"))?;
        for (i, (outcome, rec, extra)) in recordings.iter().enumerate() {
            let is_redo = *extra == Extra::Redo;
            let disturbed = match extra {
                Extra::Disturbed(k) => Some(*k),
                _ => None,
            };
            let file = format!("episodes/{i:06}.safetensors");
            let mut meta = HashMap::from([
                ("cell_version".to_string(), CELL_VERSION.to_string()),
                ("task".to_string(), task.name.clone()),
                ("object".to_string(), outcome.object.clone()),
                ("goal".to_string(), outcome.goal.name().to_string()),
                ("seed".to_string(), outcome.seed.to_string()),
                ("instruction".to_string(), instruction(outcome.goal)),
                ("redo".to_string(), is_redo.to_string()),
            ]);
            if let Some(k) = disturbed {
                meta.insert("disturbed".to_string(), k.name().to_string());
            }
            let labels = labelling.labels(i);
            write_atomic(&partial.join(&file), &encode_episode(rec, &labels, meta)?)?;
            steps += rec.steps.len();
            manifest.episodes.push(EpisodeEntry {
                file,
                seed: outcome.seed,
                object: outcome.object.clone(),
                goal: outcome.goal.name().to_string(),
                steps: rec.steps.len(),
                instruction: instruction(outcome.goal),
                redo: is_redo,
                disturbed,
                sequence: rec.ordering.clone(),
                region: outcome.start.as_ref().map(|s| s.region.clone()),
            });
        }
        write_atomic(
            &partial.join(MANIFEST),
            serde_json::to_string_pretty(&manifest)?.as_bytes(),
        )
    })?;
    Ok(steps)
}
