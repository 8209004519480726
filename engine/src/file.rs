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

use crate::config::ModelConfig;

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
    pub reads: Option<HeadInput>,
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
    /// Retrained on a frozen backbone to give the skill's whole trajectory from one look
    /// (`must open-loop`).
    #[serde(rename = "open-loop")]
    OpenLoop,
}

impl Made {
    pub fn name(self) -> &'static str {
        match self {
            Made::Trained => "trained",
            Made::Expanded => "expanded",
            Made::Finetuned => "finetuned",
            Made::OpenLoop => "open-loop",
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
    /// Its own pool and output (`progress/<skill>.safetensors`): a skill added after the
    /// backbone was trained.
    Own,
    /// Its own pool and output (`progress/<skill>.safetensors`) read in place of its row of
    /// the shared head, which stays in `progress.safetensors` as trained and is not read: a
    /// skill trained with the backbone whose progress was refined on every token
    /// (`must finetune --own-progress`).
    Override,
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
    /// Present where the heads give whole skills rather than chunks (`must open-loop`): such
    /// a model runs open loop only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop: Option<OpenLoop>,
}

/// What a model whose heads give whole skills records (`must open-loop`): a head's rows are
/// the rest of the skill's path from the look, resampled evenly onto its `chunk_len` rows,
/// and the closed loop runs them as waypoints, each held until the tool reaches it or for
/// at most `waypoint_hold` control steps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenLoop {
    pub waypoint_hold: usize,
}

impl ModelFile {
    /// The policy the file names (`toml_path` names the file in the refusal).
    pub fn kind(&self, toml_path: &Path) -> Result<PolicyKind, CheckpointError> {
        PolicyKind::from_name(&self.policy).ok_or_else(|| {
            err(
                toml_path,
                format!(
                    "unknown policy `{}` (expected must or single-head)",
                    self.policy
                ),
            )
        })
    }

    /// The action heads of a `kind` model, in order: one per skill of a MuST model,
    /// [`SINGLE_HEAD`] for a single-head one.
    pub fn head_names(&self, kind: PolicyKind) -> Vec<String> {
        match kind {
            PolicyKind::Must => self.skills.clone(),
            PolicyKind::SingleHead => vec![SINGLE_HEAD.to_string()],
        }
    }

    /// Refuse a backbone (of the folder `dir`) whose fingerprint `fp` is not the one this
    /// file records.
    pub fn check_backbone(&self, dir: &Path, fp: &str) -> Result<(), CheckpointError> {
        if fp != self.backbone_fingerprint {
            return Err(err(
                &dir.join(part_file("backbone")),
                format!(
                    "backbone fingerprint is {fp}, but model.toml records {}",
                    self.backbone_fingerprint
                ),
            ));
        }
        Ok(())
    }

    /// Head `name`'s entry and the path of its part in the folder `dir`, refused where the
    /// file has no entry for it or the head was trained on a backbone other than `fp`.
    pub fn head_part(
        &self,
        dir: &Path,
        name: &str,
        fp: &str,
    ) -> Result<(&HeadEntry, PathBuf), CheckpointError> {
        let entry = self.heads.get(name).ok_or_else(|| {
            err(
                &dir.join(MODEL_FILE),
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
        Ok((entry, path))
    }

    /// Refuse a `[heads.X]` entry (of the folder `dir`) for which `has_head(X)` is false.
    pub fn check_no_other_heads(
        &self,
        dir: &Path,
        has_head: impl Fn(&str) -> bool,
    ) -> Result<(), CheckpointError> {
        match self.heads.keys().find(|k| !has_head(k)) {
            Some(extra) => Err(err(
                &dir.join(MODEL_FILE),
                format!("[heads.{extra}] names a head the model does not have"),
            )),
            None => Ok(()),
        }
    }

    /// The skills whose progress outputs are their own parts, in `skills` order.
    pub fn own_progress(&self) -> Vec<String> {
        self.progress_parts(ProgressPart::Own)
    }

    /// The shared head's skills whose own outputs are read in place of their rows, in
    /// `skills` order.
    pub fn overriding_progress(&self) -> Vec<String> {
        self.progress_parts(ProgressPart::Override)
    }

    /// The skills whose progress output is `part`, in `skills` order.
    fn progress_parts(&self, part: ProgressPart) -> Vec<String> {
        self.skills
            .iter()
            .filter(|s| self.progress.get(*s).is_some_and(|e| e.part == part))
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

/// A [`CheckpointError`] of `path`.
pub fn err(path: &Path, reason: impl Into<String>) -> CheckpointError {
    CheckpointError {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Which policy a model is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyKind {
    /// One head per skill and a progress head (MuST).
    Must,
    /// One head for all steps, no progress head (the paper's Octo baseline).
    SingleHead,
}

impl PolicyKind {
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Must => "must",
            PolicyKind::SingleHead => "single-head",
        }
    }

    pub fn from_name(s: &str) -> Option<PolicyKind> {
        match s {
            "must" => Some(PolicyKind::Must),
            "single-head" => Some(PolicyKind::SingleHead),
            _ => None,
        }
    }
}

/// Name of the one head of a single-head model.
pub const SINGLE_HEAD: &str = "all";

/// What a head's attention pool reads from the backbone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadInput {
    /// The readout tokens, shaped for the skills trained with the backbone.
    Readouts,
    /// Every output token: the readouts and the task and observation tokens.
    Tokens,
}

pub fn part_file(part: &str) -> String {
    format!("{part}.safetensors")
}

/// An error message's first line, for a one-line refusal.
pub fn first_line(s: &str) -> String {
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
