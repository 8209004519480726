//! A model's parts as the native engine is built from them, and a model folder read into it
//! with every check the tch loader makes: the format, the fingerprint each head records of
//! its backbone, and each tensor's name and shape.

use std::path::Path;

use super::NativeModel;
use crate::file::{
    CheckpointError, HeadInput, MODEL_FILE, ModelFile, PolicyKind, err, part_file, read_model_file,
};
use crate::weights::Weights;

/// A model's weights, part by part, in the order its outputs come.
pub struct Parts {
    pub backbone: Weights,
    /// The shared progress head and the skills it covers (MuST).
    pub progress: Option<(Weights, usize)>,
    /// The own progress outputs of skills added later, in `skills` order.
    pub own_progress: Vec<Weights>,
    /// Own progress outputs read in place of shared-head columns, each with its column.
    pub overrides: Vec<(Weights, usize)>,
    /// The action heads in `skills` order (one, `all`, for a single-head model), each with
    /// what it reads.
    pub heads: Vec<(Weights, HeadInput)>,
}

impl NativeModel {
    /// The model in folder `dir` (see `backbone::checkpoint` for its layout), with its
    /// `model.toml`.
    pub fn load(dir: &Path) -> Result<(NativeModel, ModelFile), CheckpointError> {
        let file = read_model_file(dir)?;
        let toml_path = dir.join(MODEL_FILE);
        let kind = file.kind(&toml_path)?;
        let own = file.own_progress();
        if kind != PolicyKind::Must && !own.is_empty() {
            return Err(err(&toml_path, "only a MuST model has progress outputs"));
        }
        let backbone = Weights::read(&dir.join(part_file("backbone")))?;
        let fp = backbone.fingerprint();
        file.check_backbone(dir, &fp)?;
        let head_names = file.head_names(kind);
        let mut heads = Vec::new();
        for name in &head_names {
            let (entry, path) = file.head_part(dir, name, &fp)?;
            heads.push((
                Weights::read(&path)?,
                entry.reads.unwrap_or(HeadInput::Readouts),
            ));
        }
        file.check_no_other_heads(dir, |k| head_names.iter().any(|h| h == k))?;
        let progress = match kind {
            PolicyKind::Must => Some((
                Weights::read(&dir.join(part_file("progress")))?,
                file.skills.len() - own.len(),
            )),
            PolicyKind::SingleHead => None,
        };
        let own_part = |name: &str| Weights::read(&dir.join("progress").join(part_file(name)));
        let own_progress = own
            .iter()
            .map(|name| own_part(name))
            .collect::<Result<_, _>>()?;
        let overrides = file
            .overriding_progress()
            .iter()
            .map(|name| {
                let column = file.skills.iter().position(|s| s == name).expect("a skill");
                Ok((own_part(name)?, column))
            })
            .collect::<Result<_, CheckpointError>>()?;
        let parts = Parts {
            backbone,
            progress,
            own_progress,
            overrides,
            heads,
        };
        Ok((NativeModel::from_parts(&file.config, parts)?, file))
    }
}
