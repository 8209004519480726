//! The checkpoint folder:
//!
//! ```text
//! model.toml                 architecture, policy, skill order, normalisation, fingerprints
//! backbone.safetensors
//! progress.safetensors       (MuST only) the progress head trained with the backbone
//! progress/<skill>.safetensors  a skill's own progress output, for skills added later
//! heads/<skill>.safetensors  (`heads/all.safetensors` for a single-head model)
//! ```
//!
//! `model.toml` records per head (`[heads.<skill>.origin]`) and per progress output
//! (`[progress.<skill>]`) how it was made: trained with the backbone, expanded onto the
//! frozen backbone, or fine-tuned on it; from which data, task, steps and seed. Models saved
//! before these records load as they are: their parts were all trained with the backbone.
//!
//! A head records the fingerprint of the backbone it was trained on; loading refuses a head
//! whose fingerprint differs from the backbone's. A checkpoint is written into a temporary
//! sibling folder and renamed into place, so a reader never sees half of one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use crate::config::ModelConfig;
use crate::model::{Model, PolicyKind};

pub use crate::model::HeadInput;

pub const FORMAT: &str = "must-model";
/// v2: chunks are relative to the tool pose they were predicted at, suction a ±1 level.
pub const FORMAT_VERSION: u32 = 2;
pub const MODEL_FILE: &str = "model.toml";

/// Per-dimension statistics of the demonstrations: actions (chunk rows in the tool's frame)
/// as the heads predict them, and proprio as the backbone reads it. Metre-scale proprio
/// differences are small next to unit-scale features; standardised, a centimetre is visible.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
    pub proprio_mean: Vec<f32>,
    pub proprio_std: Vec<f32>,
}

impl Normalization {
    /// Identity statistics for `action_dim` actions and `proprio_dim` proprio features.
    pub fn identity(action_dim: usize, proprio_dim: usize) -> Normalization {
        Normalization {
            action_mean: vec![0.0; action_dim],
            action_std: vec![1.0; action_dim],
            proprio_mean: vec![0.0; proprio_dim],
            proprio_std: vec![1.0; proprio_dim],
        }
    }

    /// Raw proprio → what the backbone reads.
    pub fn proprio(&self, raw: &[f32]) -> Vec<f32> {
        raw.iter()
            .enumerate()
            .map(|(d, v)| (v - self.proprio_mean[d]) / self.proprio_std[d])
            .collect()
    }
}

/// What `model.toml` records about one head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadEntry {
    /// Fingerprint of the backbone this head was trained on.
    pub backbone_fingerprint: String,
    /// Version of the skill plugin whose demonstrations trained it (empty for `all`).
    pub skill_version: String,
    /// How the head was made (absent in models saved before: trained with the backbone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<Origin>,
    /// What the head reads (absent: the readouts, as every head trained with the backbone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reads: Option<crate::model::HeadInput>,
}

/// How a part of the model came to be.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Made {
    /// Trained together with the backbone (`must train`).
    Trained,
    /// Added to a trained model with its backbone frozen (`must expand`).
    Expanded,
    /// Refined on a frozen backbone, everything else frozen too (`must finetune`).
    Finetuned,
}

impl Made {
    pub fn name(self) -> &'static str {
        match self {
            Made::Trained => "trained",
            Made::Expanded => "expanded",
            Made::Finetuned => "finetuned",
        }
    }
}

/// The record of how one head or progress output was made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Origin {
    pub made: Made,
    /// The demonstrations: a dataset folder, or how they were collected.
    pub dataset: String,
    /// The task file whose episodes they are, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    pub steps: u64,
    pub seed: u64,
    /// What this part was before it was fine-tuned.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub previous: Option<Box<Origin>>,
}

impl Origin {
    /// One line for people, e.g. `expanded (tasks/x.toml, 200 episodes seed 7; 1500 steps)`.
    pub fn summary(&self) -> String {
        let task = self
            .task
            .as_deref()
            .map(|t| format!("{t}, "))
            .unwrap_or_default();
        format!(
            "{} ({task}{}; {} steps, seed {})",
            self.made.name(),
            self.dataset,
            self.steps,
            self.seed
        )
    }
}

/// Where a skill's progress output lives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ProgressPart {
    /// A row of the progress head trained with the backbone (`progress.safetensors`).
    Shared,
    /// Its own pool and output (`progress/<skill>.safetensors`).
    Own,
}

/// What `model.toml` records about one skill's progress output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProgressEntry {
    pub part: ProgressPart,
    pub origin: Origin,
}

/// The closed-loop settings a model was shipped with: what `must eval` and `must regress`
/// run it with unless a flag says otherwise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClosedLoopDefaults {
    /// Control steps between inferences.
    pub infer_every: usize,
    /// ProGSS hysteresis (0: the paper's rule).
    #[serde(default)]
    pub hysteresis: f32,
    /// Temporal ensembling's decay (absent: plain chunks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ensemble: Option<f32>,
    /// ProGSS thresholds θ that replace the plugins' own, by skill.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub thresholds: BTreeMap<String, f32>,
    /// ProGSS hysteresis of one skill, where larger than `hysteresis` (`must expand` sets it
    /// for the skill it adds).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub skill_hysteresis: BTreeMap<String, f32>,
}

/// How the model was made, for people and for `--resume`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingInfo {
    pub dataset: String,
    pub seed: u64,
    pub step: u64,
    pub steps: u64,
    pub batch_size: i64,
    pub learning_rate: f64,
    /// MuST batches per round of the schedule, by skill, where not one (`--skill-weight`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub skill_weights: BTreeMap<String, u32>,
    /// Decay of the weight average these weights are (`--ema`); absent: the last weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ema: Option<f64>,
    /// e-folding length of the action loss's weight along a chunk (`--chunk-decay`);
    /// absent: uniform.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk_decay: Option<f64>,
    /// MuST's batches each held every skill, every head updated every step
    /// (`--mixed-batches`); absent: batches alternate between skills.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub mixed_batches: bool,
    /// Share of training rows whose goal was the goal image rather than the instruction
    /// (`--goal-image-rate`, drawn per row and step); absent: instructions only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_image_rate: Option<f64>,
}

/// The contents of `model.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    pub format: String,
    pub format_version: u32,
    pub policy: String,
    /// Skill order of the progress head.
    pub skills: Vec<String>,
    pub backbone_fingerprint: String,
    pub config: ModelConfig,
    pub normalization: Normalization,
    pub training: TrainingInfo,
    /// For each skill of several segments: the upper progress bound `α_j` of each segment,
    /// averaged over the demonstrations (the last is 1). ProGSS reads the running segment
    /// off them; a model without them reports skills only.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub segment_bounds: BTreeMap<String, Vec<f32>>,
    /// The closed-loop settings the model was shipped with (absent: the host's defaults).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closed_loop: Option<ClosedLoopDefaults>,
    pub heads: BTreeMap<String, HeadEntry>,
    /// Per skill, where its progress output lives and how it was made (absent in models
    /// saved before: every skill a row of the shared head, trained with the backbone).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub progress: BTreeMap<String, ProgressEntry>,
}

impl ModelFile {
    /// The skills whose progress outputs are their own parts, in `skills` order.
    pub fn own_progress(&self) -> Vec<String> {
        self.skills
            .iter()
            .filter(|s| {
                self.progress
                    .get(*s)
                    .is_some_and(|e| e.part == ProgressPart::Own)
            })
            .cloned()
            .collect()
    }

    /// How a skill's head was made (a head with no record was trained with the backbone).
    pub fn head_origin(&self, skill: &str) -> Option<Origin> {
        let entry = self.heads.get(skill)?;
        Some(
            entry
                .origin
                .clone()
                .unwrap_or_else(|| self.trained_origin()),
        )
    }

    /// How a skill's progress output was made.
    pub fn progress_origin(&self, skill: &str) -> Option<Origin> {
        if !self.skills.iter().any(|s| s == skill) || self.policy != "must" {
            return None;
        }
        Some(
            self.progress
                .get(skill)
                .map(|e| e.origin.clone())
                .unwrap_or_else(|| self.trained_origin()),
        )
    }

    /// The origin of a part trained with the backbone by this model's `[training]` run.
    pub fn trained_origin(&self) -> Origin {
        Origin {
            made: Made::Trained,
            dataset: self.training.dataset.clone(),
            task: None,
            steps: self.training.steps,
            seed: self.training.seed,
            previous: None,
        }
    }
}

/// A checkpoint could not be used.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct CheckpointError {
    pub path: PathBuf,
    pub reason: String,
}

fn err(path: &Path, reason: impl Into<String>) -> CheckpointError {
    CheckpointError {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// A 64-bit FNV-1a fingerprint of a store's variables: names, shapes and values.
pub fn fingerprint(vs: &nn::VarStore) -> String {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for (name, t) in vars {
        eat(name.as_bytes());
        for s in t.size() {
            eat(&s.to_le_bytes());
        }
        let flat = t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1);
        let values: Vec<f32> = Vec::<f32>::try_from(&flat).unwrap_or_default();
        for v in values {
            eat(&v.to_le_bytes());
        }
    }
    format!("{h:016x}")
}

fn part_file(part: &str) -> String {
    format!("{part}.safetensors")
}

/// Load a part's weights from `file` into `vs`, checking that names and shapes match
/// exactly (what [`load`] does for each of a model's files).
pub fn load_part(vs: &mut nn::VarStore, file: &Path) -> Result<(), CheckpointError> {
    let tensors = Tensor::read_safetensors(file).map_err(|e| {
        err(
            file,
            format!(
                "truncated or corrupt safetensors file ({})",
                first_line(&e.to_string())
            ),
        )
    })?;
    let mut vars = vs.variables();
    let mut seen = 0;
    for (name, src) in &tensors {
        let Some(dst) = vars.get_mut(name) else {
            return Err(err(
                file,
                format!("unexpected tensor `{name}` (not in this architecture)"),
            ));
        };
        if dst.size() != src.size() {
            return Err(err(
                file,
                format!(
                    "tensor `{name}` has shape {:?}, the architecture needs {:?}",
                    src.size(),
                    dst.size()
                ),
            ));
        }
        tch::no_grad(|| dst.copy_(src));
        seen += 1;
    }
    if seen != vars.len() {
        let missing: Vec<&String> = vars
            .keys()
            .filter(|k| !tensors.iter().any(|(n, _)| n == *k))
            .collect();
        return Err(err(file, format!("missing tensors: {missing:?}")));
    }
    Ok(())
}

fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or("").to_string()
}

/// Read `model.toml` alone.
pub fn read_model_file(dir: &Path) -> Result<ModelFile, CheckpointError> {
    let path = dir.join(MODEL_FILE);
    let text =
        std::fs::read_to_string(&path).map_err(|e| err(&path, format!("cannot read ({e})")))?;
    let file: ModelFile =
        toml::from_str(&text).map_err(|e| err(&path, e.message().replace('\n', " ")))?;
    if file.format != FORMAT || file.format_version != FORMAT_VERSION {
        return Err(err(
            &path,
            format!(
                "format `{}` v{}, expected `{FORMAT}` v{FORMAT_VERSION}",
                file.format, file.format_version
            ),
        ));
    }
    file.config.validate().map_err(|e| err(&path, e))?;
    let a = file.config.action_dim as usize;
    let n = &file.normalization;
    if n.action_mean.len() != a || n.action_std.len() != a {
        return Err(err(
            &path,
            format!("action normalisation statistics must have {a} entries"),
        ));
    }
    let pd = file.config.proprio_dim as usize;
    if n.proprio_mean.len() != pd || n.proprio_std.len() != pd {
        return Err(err(
            &path,
            format!("proprio normalisation statistics must have {pd} entries"),
        ));
    }
    for (skill, bounds) in &file.segment_bounds {
        let ordered = bounds.windows(2).all(|w| w[0] <= w[1]);
        if bounds.len() < 2 || !ordered || bounds.iter().any(|b| !(0.0..=1.0).contains(b)) {
            return Err(err(
                &path,
                format!(
                    "segment_bounds.{skill}: expected two or more rising bounds in [0, 1], got {bounds:?}"
                ),
            ));
        }
    }
    if let Some(extra) = file.progress.keys().find(|k| !file.skills.contains(k)) {
        return Err(err(
            &path,
            format!("[progress.{extra}] names a skill the model does not have"),
        ));
    }
    let own = file.own_progress();
    if !file.skills.ends_with(&own) {
        return Err(err(
            &path,
            format!(
                "skills with their own progress output ({own:?}) must come after the shared head's in `skills`"
            ),
        ));
    }
    Ok(file)
}

/// Load a whole checkpoint folder onto `device`.
pub fn load(dir: &Path, device: Device) -> Result<(Model, ModelFile), CheckpointError> {
    let file = read_model_file(dir)?;
    let toml_path = dir.join(MODEL_FILE);
    let kind = PolicyKind::from_name(&file.policy).ok_or_else(|| {
        err(
            &toml_path,
            format!(
                "unknown policy `{}` (expected must or single-head)",
                file.policy
            ),
        )
    })?;
    let own = file.own_progress();
    let mut model = if own.is_empty() {
        Model::new(file.config.clone(), kind, file.skills.clone(), device)
    } else {
        if kind != PolicyKind::Must {
            return Err(err(&toml_path, "only a MuST model has progress outputs"));
        }
        let shared = file.skills[..file.skills.len() - own.len()].to_vec();
        Model::with_own_progress(file.config.clone(), shared, &own, device)
    };
    load_part(&mut model.backbone.vs, &dir.join(part_file("backbone")))?;
    let fp = fingerprint(&model.backbone.vs);
    if fp != file.backbone_fingerprint {
        return Err(err(
            &dir.join(part_file("backbone")),
            format!(
                "backbone fingerprint is {fp}, but model.toml records {}",
                file.backbone_fingerprint
            ),
        ));
    }
    if let Some(p) = model.progress.as_mut() {
        load_part(&mut p.vs, &dir.join(part_file("progress")))?;
    }
    for (name, p) in model.progress_outputs.iter_mut() {
        load_part(&mut p.vs, &dir.join("progress").join(part_file(name)))?;
    }
    for (name, head) in model.heads.iter_mut() {
        let entry = file.heads.get(name).ok_or_else(|| {
            err(
                &toml_path,
                format!("no [heads.{name}] entry for head `{name}`"),
            )
        })?;
        let path = dir.join("heads").join(part_file(name));
        if entry.backbone_fingerprint != fp {
            return Err(err(
                &path,
                format!(
                    "head `{name}` was trained on backbone {}, but this backbone is {fp}",
                    entry.backbone_fingerprint
                ),
            ));
        }
        load_part(&mut head.vs, &path)?;
        head.module.reads = entry.reads.unwrap_or(HeadInput::Readouts);
    }
    if let Some(extra) = file.heads.keys().find(|k| model.head_index(k).is_none()) {
        return Err(err(
            &toml_path,
            format!("[heads.{extra}] names a head the model does not have"),
        ));
    }
    Ok((model, file))
}

/// Write a checkpoint folder atomically (built at a sibling, then renamed onto `dir`,
/// replacing an older one).
pub fn save(model: &Model, file: &ModelFile, dir: &Path) -> anyhow::Result<()> {
    let write = |tmp: &Path| -> anyhow::Result<()> {
        atomic_fs::create_dir(&tmp.join("heads"))?;
        if !model.progress_outputs.is_empty() {
            atomic_fs::create_dir(&tmp.join("progress"))?;
        }
        model.backbone.vs.save(tmp.join(part_file("backbone")))?;
        if let Some(p) = &model.progress {
            p.vs.save(tmp.join(part_file("progress")))?;
        }
        for (n, p) in &model.progress_outputs {
            p.vs.save(tmp.join("progress").join(part_file(n)))?;
        }
        for (n, h) in &model.heads {
            h.vs.save(tmp.join("heads").join(part_file(n)))?;
        }
        atomic_fs::write_atomic(
            &tmp.join(MODEL_FILE),
            toml::to_string_pretty(file)?.as_bytes(),
        )
    };
    atomic_fs::publish_dir(dir, true, write)
        .map_err(|e| anyhow::anyhow!("writing checkpoint {}: {e}", dir.display()))
}
