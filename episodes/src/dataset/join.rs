//! Joining datasets of different tasks into one to train on (`must join`): the skills of
//! all, united in the order they first appear; every episode keeps the ordering it ran, as
//! indices into the united skills, and is labelled again against them. A skill outside an
//! episode's task is `ρ = 1` throughout it (the labeller's rule for a skill not in the
//! sequence), so a model trained on the join learns each task's progress as its own data
//! gives it: e.g. pick-n-pack (flip, pick, pack, push) beside multi-sequence pick-n-pack
//! (flip, pick, pack in two orderings).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use super::format::{
    Dataset, EpisodeEntry, MANIFEST, Manifest, SkillEntry, i32s, le_bytes, tensor,
};
use super::labels::{EpisodeTrace, progress};
use crate::fsutil::{create_dir, publish_dir, write_atomic};

/// Join the whole datasets `parts` into `out` (which must not exist); the episodes written.
pub fn join(parts: &[PathBuf], out: &Path) -> anyhow::Result<usize> {
    if out.exists() {
        anyhow::bail!(
            "{} already exists; choose another --out or remove it",
            out.display()
        );
    }
    if parts.len() < 2 {
        anyhow::bail!("give two datasets or more to join");
    }
    let sets: Vec<Dataset> = parts
        .iter()
        .map(|p| Dataset::open(p))
        .collect::<anyhow::Result<_>>()?;
    let first = &sets[0].manifest;
    for set in &sets {
        let m = &set.manifest;
        if m.shard.is_some() {
            anyhow::bail!(
                "{}: a shard; merge its run's shards first (`must merge`)",
                set.dir.display()
            );
        }
        for (what, same) in [
            ("cell_version", m.cell_version == first.cell_version),
            ("obs_stride", m.obs_stride == first.obs_stride),
            ("image_shape", m.image_shape == first.image_shape),
            ("proprio_dim", m.proprio_dim == first.proprio_dim),
            ("action_dim", m.action_dim == first.action_dim),
            ("camera_noise", m.camera_noise == first.camera_noise),
        ] {
            if !same {
                anyhow::bail!(
                    "{}: its `{what}` differs from {}'s; joined datasets agree on everything but their tasks",
                    set.dir.display(),
                    sets[0].dir.display()
                );
            }
        }
    }
    let (skills, remaps) = united_skills(&sets)?;
    let segments: Vec<usize> = skills.iter().map(|s| s.segments.len()).collect();
    let max_execution: Vec<usize> = skills.iter().map(|s| s.max_execution).collect();
    let tasks: Vec<&str> = sets.iter().map(|s| s.manifest.task.as_str()).collect();
    let mut manifest = Manifest::new(
        &tasks.join("+"),
        first.seed,
        skills,
        first
            .sequence
            .iter()
            .map(|&k| remaps[0][k as usize])
            .collect(),
        first.obs_stride,
        first.perturbation,
    );
    manifest.camera_noise = first.camera_noise;
    publish_dir(out, false, |partial| {
        create_dir(&partial.join("episodes"))?;
        for (set, remap) in sets.iter().zip(&remaps) {
            for entry in &set.manifest.episodes {
                let sequence: Vec<u16> = entry
                    .sequence
                    .as_deref()
                    .unwrap_or(&set.manifest.sequence)
                    .iter()
                    .map(|&k| remap[k as usize])
                    .collect();
                let labels = Relabel {
                    remap,
                    sequence: &sequence,
                    segments: &segments,
                    max_execution: &max_execution,
                };
                let mut copied =
                    copy_episode(partial, manifest.episodes.len(), &set.dir, entry, labels)?;
                copied.sequence = Some(sequence);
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

/// The skills of all `sets` in the order they first appear, each the longest execution
/// over the sets and the latest version that every set's fits; and per set, its skills'
/// indices into them.
fn united_skills(sets: &[Dataset]) -> anyhow::Result<(Vec<SkillEntry>, Vec<Vec<u16>>)> {
    let mut skills: Vec<SkillEntry> = Vec::new();
    let mut remaps = Vec::new();
    for set in sets {
        let mut remap = Vec::new();
        for s in &set.manifest.skills {
            let at = match skills.iter().position(|u| u.name == s.name) {
                Some(i) => {
                    let u = &mut skills[i];
                    if u.segments != s.segments {
                        anyhow::bail!(
                            "{}: skill `{}` has segments [{}] here but [{}] in an earlier dataset",
                            set.dir.display(),
                            s.name,
                            s.segments.join(", "),
                            u.segments.join(", ")
                        );
                    }
                    if crate::plugins::version_fits(&u.version, &s.version) {
                        u.version = s.version.clone();
                    } else if !crate::plugins::version_fits(&s.version, &u.version) {
                        anyhow::bail!(
                            "{}: made by {} {}, which does not fit {} {} of an earlier dataset",
                            set.dir.display(),
                            s.name,
                            s.version,
                            u.name,
                            u.version
                        );
                    }
                    u.max_execution = u.max_execution.max(s.max_execution);
                    i
                }
                None => {
                    skills.push(s.clone());
                    skills.len() - 1
                }
            };
            remap.push(at as u16);
        }
        remaps.push(remap);
    }
    Ok((skills, remaps))
}

/// How an episode copied into another dataset is labelled again: its `skill` indices mapped
/// through `remap` (into the united skills; the identity for `merge`'s shards), its
/// `progress` computed over them for `sequence` (new indices) against `max_execution`.
#[derive(Clone, Copy)]
pub(super) struct Relabel<'a> {
    pub remap: &'a [u16],
    pub sequence: &'a [u16],
    pub segments: &'a [usize],
    pub max_execution: &'a [usize],
}

/// Episode `entry` of the dataset in `dir`, relabelled by `labels`, written as episode
/// `index` of the dataset being built in `partial`; its entry there (the file renamed).
pub(super) fn copy_episode(
    partial: &Path,
    index: usize,
    dir: &Path,
    entry: &EpisodeEntry,
    labels: Relabel,
) -> anyhow::Result<EpisodeEntry> {
    let src = dir.join(&entry.file);
    let bytes = std::fs::read(&src).map_err(|e| anyhow::anyhow!("{}: {e}", src.display()))?;
    let file = format!("episodes/{index:06}.safetensors");
    write_atomic(
        &partial.join(&file),
        &relabel(&bytes, &src, entry.steps, labels)?,
    )?;
    Ok(EpisodeEntry {
        file,
        ..entry.clone()
    })
}

/// An episode file relabelled by `labels`; the steps it is labelled from are read and
/// checked as `Dataset::episode` reads them. Every other tensor is kept.
fn relabel(bytes: &[u8], file: &Path, steps: usize, labels: Relabel) -> anyhow::Result<Vec<u8>> {
    let Relabel {
        remap,
        sequence,
        segments,
        max_execution,
    } = labels;
    let corrupt = |e: safetensors::SafeTensorError| {
        anyhow::anyhow!(
            "{}: truncated or corrupt safetensors file ({e})",
            file.display()
        )
    };
    let st = SafeTensors::deserialize(bytes).map_err(corrupt)?;
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(corrupt)?;
    let ints = |name: &str| -> anyhow::Result<Vec<i32>> {
        let t = tensor(&st, name, Dtype::I32, &[steps], file)?;
        Ok(i32s(t.data()))
    };
    let skill: Vec<u16> = ints("skill")?
        .into_iter()
        .map(|k| {
            remap.get(k as usize).copied().ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: skill index {k} outside its dataset's skills",
                    file.display()
                )
            })
        })
        .collect::<anyhow::Result<_>>()?;
    let segment: Vec<u16> = ints("segment")?.into_iter().map(|v| v as u16).collect();
    let contact: Vec<bool> = tensor(&st, "contact", Dtype::U8, &[steps], file)?
        .data()
        .iter()
        .map(|&b| b != 0)
        .collect();
    let trace = EpisodeTrace {
        skill: &skill,
        segment: &segment,
        contact: &contact,
        sequence,
    };
    let n = segments.len();
    let labels = progress(&trace, n, segments, max_execution);
    let label_bytes = le_bytes(labels.iter().flatten().map(|x| x.to_le_bytes()));
    let skill_bytes = le_bytes(skill.iter().map(|&k| (k as i32).to_le_bytes()));
    let mut views: Vec<(String, TensorView)> = st.tensors();
    for (name, view) in views.iter_mut() {
        match name.as_str() {
            "progress" => *view = TensorView::new(Dtype::F32, vec![steps, n], &label_bytes)?,
            "skill" => *view = TensorView::new(Dtype::I32, vec![steps], &skill_bytes)?,
            _ => {}
        }
    }
    let meta: Option<HashMap<String, String>> = header.metadata().clone();
    super::format::sorted_header(safetensors::serialize(views, meta)?)
}
