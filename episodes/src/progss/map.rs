//! ProGSS over several demonstrated sequences (paper Alg. 1): the map of the
//! demonstrations' progress trajectories, one point per demonstrated step (its progress
//! labels, one value per skill of the task) tagged with the ordering it was demonstrated
//! in. At each look ProGSS finds the point nearest the model's ρ, takes its ordering, and
//! runs that ordering's first skill still below its threshold. From states demonstrated in
//! two orderings the model's ρ lies between them, and which is nearer varies from episode
//! to episode: that is what keeps both in use instead of collapsing to one.
//!
//! A model keeps a map per task as `sequences/<task>.json` (written by `must map-sequences`).

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::dataset::Dataset;
use crate::task::Task;

/// The folder of a model that holds its maps.
pub const MAP_DIR: &str = "sequences";
/// Progress is kept to this step in the map (points closer than it are one).
const GRID: f32 = 0.01;

/// The demonstrated progress trajectories of a task of several sequences.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SequenceMap {
    pub task: String,
    /// The task's skills: the order of each point's values.
    pub skills: Vec<String>,
    /// The demonstrated orderings, by skill name.
    pub orderings: Vec<Vec<String>>,
    /// Progress points, each one value per skill (on a grid of 0.01, one point per cell and
    /// ordering).
    pub points: Vec<Vec<f32>>,
    /// Per point: index into `orderings`.
    pub ordering_of: Vec<u16>,
}

impl SequenceMap {
    /// The map of a dataset recorded from a task of several sequences: each episode's
    /// labels, tagged with the ordering its skills ran in.
    pub fn from_dataset(ds: &Dataset) -> anyhow::Result<SequenceMap> {
        let m = &ds.manifest;
        let skills: Vec<String> = m.skills.iter().map(|s| s.name.clone()).collect();
        let mut orderings: Vec<Vec<u16>> = Vec::new();
        let mut seen = HashSet::new();
        let mut points = Vec::new();
        let mut ordering_of = Vec::new();
        for (i, e) in m.episodes.iter().enumerate() {
            let Some(order) = &e.sequence else { continue };
            let tag = match orderings.iter().position(|o| o == order) {
                Some(t) => t,
                None => {
                    orderings.push(order.clone());
                    orderings.len() - 1
                }
            };
            for row in ds.episode(i)?.progress {
                let cell: Vec<i32> = row.iter().map(|v| (v / GRID).round() as i32).collect();
                if seen.insert((tag, cell.clone())) {
                    points.push(cell.iter().map(|&c| c as f32 * GRID).collect());
                    ordering_of.push(tag as u16);
                }
            }
        }
        if orderings.len() < 2 {
            anyhow::bail!(
                "{}: its episodes were demonstrated in {} ordering(s); a map of sequences needs a dataset of a task of several (`starts` in its task file)",
                ds.dir.display(),
                orderings.len()
            );
        }
        Ok(SequenceMap {
            task: m.task.clone(),
            orderings: orderings
                .iter()
                .map(|o| o.iter().map(|&k| skills[k as usize].clone()).collect())
                .collect(),
            skills,
            points,
            ordering_of,
        })
    }

    /// Where `model_dir` keeps the map of `task`.
    pub fn path(model_dir: &Path, task: &str) -> PathBuf {
        model_dir.join(MAP_DIR).join(format!("{task}.json"))
    }

    /// The map `model_dir` keeps for `task`, checked against the task's skills and
    /// orderings. Every error names the file.
    pub fn load(model_dir: &Path, task: &Task) -> anyhow::Result<SequenceMap> {
        let path = Self::path(model_dir, &task.name);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            anyhow::anyhow!(
                "{}: no map of the sequences of task `{}` ({e}); make one with `must map-sequences --model {} --data DATASET` from demonstrations of {}",
                path.display(),
                task.name,
                model_dir.display(),
                task.path.display()
            )
        })?;
        let map: SequenceMap = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: not a map of sequences ({e})", path.display()))?;
        if map.skills != task.sequence {
            anyhow::bail!(
                "{}: mapped for skills [{}], but task `{}` has [{}]",
                path.display(),
                map.skills.join(", "),
                task.name,
                task.sequence.join(", ")
            );
        }
        let n = map.skills.len();
        if map.points.len() != map.ordering_of.len()
            || map.points.iter().any(|p| p.len() != n)
            || map
                .ordering_of
                .iter()
                .any(|&t| t as usize >= map.orderings.len())
        {
            anyhow::bail!(
                "{}: its points and their orderings do not agree",
                path.display()
            );
        }
        let listed: Vec<Vec<String>> = task
            .starts
            .iter()
            .flat_map(|s| {
                s.sequences
                    .iter()
                    .map(|o| o.iter().map(|&k| task.sequence[k].clone()).collect())
            })
            .collect();
        if let Some(o) = map.orderings.iter().find(|o| !listed.contains(o)) {
            anyhow::bail!(
                "{}: maps ordering [{}], which {} does not list",
                path.display(),
                o.join(", "),
                task.path.display()
            );
        }
        Ok(map)
    }

    /// Write the map into `model_dir` (whole or not at all).
    pub fn save(&self, model_dir: &Path) -> anyhow::Result<PathBuf> {
        let path = Self::path(model_dir, &self.task);
        atomic_fs::create_dir(&model_dir.join(MAP_DIR))?;
        atomic_fs::write_atomic(&path, serde_json::to_string(self)?.as_bytes())?;
        Ok(path)
    }

    /// Copy every map `from` keeps into the model folder being written at `to` (a model
    /// made from another keeps its maps: its progress outputs are the same or refined).
    pub fn copy_all(from: &Path, to: &Path) -> anyhow::Result<()> {
        let dir = from.join(MAP_DIR);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return Ok(());
        };
        atomic_fs::create_dir(&to.join(MAP_DIR))?;
        for e in entries {
            let e = e?;
            std::fs::copy(e.path(), to.join(MAP_DIR).join(e.file_name()))
                .map_err(|err| anyhow::anyhow!("{}: {err}", e.path().display()))?;
        }
        Ok(())
    }

    /// The orderings as positions into the map's skills.
    pub fn positions(&self) -> Vec<Vec<usize>> {
        self.orderings
            .iter()
            .map(|o| {
                o.iter()
                    .map(|s| self.skills.iter().position(|k| k == s).expect("checked"))
                    .collect()
            })
            .collect()
    }

    /// Index of the ordering of the point nearest `rho` (Euclidean; the first of equals).
    pub fn nearest(&self, rho: &[f32]) -> usize {
        let mut best = (f32::INFINITY, 0u16);
        for (p, &tag) in self.points.iter().zip(&self.ordering_of) {
            let d: f32 = p.iter().zip(rho).map(|(a, b)| (a - b) * (a - b)).sum();
            if d < best.0 {
                best = (d, tag);
            }
        }
        best.1 as usize
    }
}
