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

use std::path::Path;

use tch::{Device, Kind, Tensor, nn};

use crate::model::Model;

pub use engine::file::{
    CheckpointError, ClosedLoopDefaults, FORMAT, FORMAT_VERSION, HeadEntry, HeadInput, MODEL_FILE,
    Made, ModelFile, Normalization, OpenLoop, Origin, ProgressEntry, ProgressPart, TrainingInfo,
    part_file, read_model_file,
};
use engine::file::{err, first_line};
use engine::weights::{self, Weights};

/// A store's variables as the native engine takes them (names as its file names them).
pub fn weights_of(vs: &nn::VarStore, file: &str) -> Weights {
    let tensors = vs.variables().into_iter().map(|(name, t)| {
        let flat = t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1);
        let tensor = weights::Tensor {
            shape: t.size().iter().map(|&s| s as usize).collect(),
            values: Vec::<f32>::try_from(&flat).unwrap_or_default(),
        };
        (name, tensor)
    });
    Weights::of(file, tensors)
}

/// A 64-bit FNV-1a fingerprint of a store's variables: names, shapes and values (the
/// fingerprint of the same part read from its file, [`Weights::fingerprint`]).
pub fn fingerprint(vs: &nn::VarStore) -> String {
    weights_of(vs, "").fingerprint()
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

/// Load a whole checkpoint folder onto `device`.
pub fn load(dir: &Path, device: Device) -> Result<(Model, ModelFile), CheckpointError> {
    let file = read_model_file(dir)?;
    let toml_path = dir.join(MODEL_FILE);
    let kind = file.kind(&toml_path)?;
    let own = file.own_progress();
    let mut model = if own.is_empty() {
        Model::new(file.config.clone(), kind, file.skills.clone(), device)
    } else {
        if kind != crate::PolicyKind::Must {
            return Err(err(&toml_path, "only a MuST model has progress outputs"));
        }
        let shared = file.skills[..file.skills.len() - own.len()].to_vec();
        Model::with_own_progress(file.config.clone(), shared, &own, device)
    };
    for name in file.overriding_progress() {
        if kind != crate::PolicyKind::Must {
            return Err(err(&toml_path, "only a MuST model has progress outputs"));
        }
        model.add_progress_override(&name);
    }
    load_part(&mut model.backbone.vs, &dir.join(part_file("backbone")))?;
    let fp = fingerprint(&model.backbone.vs);
    file.check_backbone(dir, &fp)?;
    if let Some(p) = model.progress.as_mut() {
        load_part(&mut p.vs, &dir.join(part_file("progress")))?;
    }
    for (name, p) in model
        .progress_outputs
        .iter_mut()
        .chain(model.progress_overrides.iter_mut())
    {
        load_part(&mut p.vs, &dir.join("progress").join(part_file(name)))?;
    }
    for (name, head) in model.heads.iter_mut() {
        let (entry, path) = file.head_part(dir, name, &fp)?;
        load_part(&mut head.vs, &path)?;
        head.module.reads = entry.reads.unwrap_or(HeadInput::Readouts);
    }
    file.check_no_other_heads(dir, |k| model.head_index(k).is_some())?;
    Ok((model, file))
}

/// Write a checkpoint folder atomically (built at a sibling, then renamed onto `dir`,
/// replacing an older one).
pub fn save(model: &Model, file: &ModelFile, dir: &Path) -> anyhow::Result<()> {
    save_with(model, file, dir, |_| Ok(()))
}

/// [`save`], with `extra` writing more files into the folder before it is published (a
/// model's loss curve): a reader sees the model with them or no model at all.
pub fn save_with(
    model: &Model,
    file: &ModelFile,
    dir: &Path,
    extra: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let write = |tmp: &Path| -> anyhow::Result<()> {
        atomic_fs::create_dir(&tmp.join("heads"))?;
        if !model.progress_outputs.is_empty() || !model.progress_overrides.is_empty() {
            atomic_fs::create_dir(&tmp.join("progress"))?;
        }
        model.backbone.vs.save(tmp.join(part_file("backbone")))?;
        if let Some(p) = &model.progress {
            p.vs.save(tmp.join(part_file("progress")))?;
        }
        for (n, p) in model
            .progress_outputs
            .iter()
            .chain(&model.progress_overrides)
        {
            p.vs.save(tmp.join("progress").join(part_file(n)))?;
        }
        for (n, h) in &model.heads {
            h.vs.save(tmp.join("heads").join(part_file(n)))?;
        }
        atomic_fs::write_atomic(
            &tmp.join(MODEL_FILE),
            toml::to_string_pretty(file)?.as_bytes(),
        )?;
        extra(tmp)
    };
    atomic_fs::publish_dir(dir, true, write)
        .map_err(|e| anyhow::anyhow!("writing checkpoint {}: {e}", dir.display()))
}
