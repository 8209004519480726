//! The whole of `must expand` and `must finetune`: check the request against the model, the
//! plugins and the task, gather demonstrations, cache the frozen backbone's features, train
//! the skill's parts, and write a complete new model. The source model is only read; the
//! output appears whole or not at all.

use std::path::{Path, PathBuf};
use std::time::Instant;

use backbone::{
    HeadEntry, Made, Model, ModelFile, Origin, PolicyKind, ProgressEntry, ProgressPart, SINGLE_HEAD,
};

use super::{FeatureCache, FrozenOptions, ProgressTarget, Targets, train_parts};
use crate::cell::Catalogue;
use crate::dataset::{CollectPlan, Dataset, collect};
use crate::episode::Perturbation;
use crate::plugins::{Plugin, Registry};
use crate::task::Task;
use crate::train::{LossPoint, load_samples_normalized};

/// Perturbation of the collected demonstrations: the shipped models' recipe (DART-style
/// excursions, so the demonstrations show recoveries; `scripts/train-default.sh`).
pub const DEMO_PERTURBATION: Perturbation = Perturbation {
    rate: 0.6,
    max_offset: 0.03,
};

/// What a run changes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Add a skill the model lacks (with `force`, train a skill it has afresh).
    Expand { force: bool },
    /// Refine a skill the model has, and what of its progress output; with `keep_head`,
    /// its progress output alone (`--progress-only`).
    Finetune {
        progress: ProgressRefinement,
        keep_head: bool,
    },
}

impl Mode {
    /// Whether the run leaves the skill's head bit for bit as the source's
    /// (`finetune --progress-only`).
    pub fn keeps_head(self) -> bool {
        matches!(
            self,
            Mode::Finetune {
                keep_head: true,
                ..
            }
        )
    }
}

/// What `must finetune` does to the skill's progress output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProgressRefinement {
    /// Leave it as it is.
    Keep,
    /// Refine it where it lives: its own output, or its row of the shared head
    /// (`--with-progress`).
    Refine,
    /// Give a skill of the shared head a fresh output of its own over every token, read in
    /// place of its row from now on (`--own-progress`).
    Own,
}

/// Where the demonstrations come from.
#[derive(Clone, Debug)]
pub enum Demos {
    /// Collect `episodes` expert episodes of the request's task (the skill alone without
    /// one) from `seed`.
    Collect { episodes: u64, seed: u64 },
    /// A dataset made by `must collect`.
    Dataset(PathBuf),
}

/// One expand or finetune run.
pub struct Request<'a> {
    pub model_dir: &'a Path,
    pub skill: &'a str,
    pub out: &'a Path,
    pub mode: Mode,
    /// The task the skill is learnt in, checked against the model and the skill whatever
    /// the demonstrations' source (None: the skill alone).
    pub task: Option<&'a Path>,
    pub demos: Demos,
    pub opts: FrozenOptions,
    pub registry: &'a Registry,
    /// ProGSS hysteresis the model records for an added skill (expand only).
    pub hysteresis: f32,
    /// Where the model runs (`--device`).
    pub device: tch::Device,
    /// What the cameras do to the collected demonstrations' images (`--camera-noise`).
    pub camera: crate::cell::CameraNoise,
}

/// What a run did, and where its time went.
pub struct Summary {
    pub samples: usize,
    pub skill_samples: usize,
    pub episodes: usize,
    pub collect_secs: f64,
    pub cache_secs: f64,
    pub train_secs: f64,
    pub losses: Vec<LossPoint>,
    /// Whether a progress output was trained (else its loss is not measured).
    pub trained_progress: bool,
    /// Whether the head was trained (else its loss is measured, the head kept).
    pub trained_head: bool,
}

/// Refuse, in one line naming the file or value, what cannot be done.
fn check(
    req: &Request,
    file: &ModelFile,
    plugin: Option<&Plugin>,
    task: Option<&Task>,
) -> anyhow::Result<()> {
    let model = req.model_dir.display();
    if file.policy == PolicyKind::SingleHead.name() {
        check_single_head(req, file, task)?;
        return check_out(req);
    }
    if file.policy != PolicyKind::Must.name() {
        anyhow::bail!(
            "{model}: a {} model has no skill heads to expand or fine-tune",
            file.policy
        );
    }
    let plugin = plugin.expect("a MuST request has its skill's plugin");
    let has = file.skills.iter().any(|s| s == req.skill);
    match req.mode {
        Mode::Expand { force: false } if has => anyhow::bail!(
            "{model}: the model already has a head for `{}`; use --force to train it afresh, or `must finetune` to refine it",
            req.skill
        ),
        Mode::Finetune { .. } if !has => anyhow::bail!(
            "{model}: the model has no head for `{}`; add it with `must expand`",
            req.skill
        ),
        Mode::Finetune {
            progress: ProgressRefinement::Own,
            ..
        } if file
            .progress
            .get(req.skill)
            .is_some_and(|e| e.part != ProgressPart::Shared) =>
        {
            anyhow::bail!(
                "{model}: `{}` already has a progress output of its own; refine it with --with-progress",
                req.skill
            )
        }
        _ => {}
    }
    plugin.check_head_shape(
        [file.config.chunk_len, file.config.action_dim],
        &model.to_string(),
    )?;
    if let Some(task) = task {
        if !task.sequence.iter().any(|s| s == req.skill) {
            anyhow::bail!(
                "task file {}: the sequence [{}] does not contain `{}`",
                task.path.display(),
                task.sequence.join(", "),
                req.skill
            );
        }
        if let Some(untrained) = task
            .sequence
            .iter()
            .find(|s| *s != req.skill && !file.skills.contains(s))
        {
            anyhow::bail!(
                "task file {}: skill `{untrained}` is untrained in {model}; expand it first",
                task.path.display()
            );
        }
    }
    check_out(req)
}

/// An output that exists is never replaced.
fn check_out(req: &Request) -> anyhow::Result<()> {
    if req.out.exists() {
        anyhow::bail!(
            "{} already exists; choose another --out or remove it",
            req.out.display()
        );
    }
    Ok(())
}

/// [`check`] for a single-head model: only `finetune --skill all` (its one head, on every
/// skill's steps of a task), without a progress output it does not have.
fn check_single_head(req: &Request, file: &ModelFile, task: Option<&Task>) -> anyhow::Result<()> {
    let model = req.model_dir.display();
    match req.mode {
        Mode::Expand { .. } => anyhow::bail!(
            "{model}: a single-head model has no skill heads to add to; retrain it with `must train --policy single-head`"
        ),
        Mode::Finetune {
            progress: ProgressRefinement::Refine | ProgressRefinement::Own,
            ..
        } => {
            anyhow::bail!(
                "{model}: a single-head model has no progress head; drop --with-progress, --own-progress and --progress-only"
            )
        }
        Mode::Finetune { .. } => {}
    }
    if req.skill != SINGLE_HEAD {
        anyhow::bail!(
            "--skill {}: a single-head model has one head, `{SINGLE_HEAD}`, trained on every skill's steps; give --skill {SINGLE_HEAD}",
            req.skill
        );
    }
    match (task, &req.demos) {
        (Some(task), _) => {
            if let Some(untrained) = task.sequence.iter().find(|s| !file.skills.contains(s)) {
                anyhow::bail!(
                    "task file {}: skill `{untrained}` is not among the skills {model} was trained on",
                    task.path.display()
                );
            }
        }
        (None, Demos::Collect { .. }) => {
            anyhow::bail!("{model}: a single head learns whole tasks; give --task or --data")
        }
        (None, Demos::Dataset(_)) => {}
    }
    Ok(())
}

/// A single head learns from every skill of the dataset: each the model was trained on,
/// made by the loaded plugin's version (where one is loaded).
fn check_single_head_data(
    ds: &Dataset,
    file: &ModelFile,
    registry: &Registry,
) -> anyhow::Result<()> {
    for s in &ds.manifest.skills {
        if !file.skills.contains(&s.name) {
            anyhow::bail!(
                "{}: skill `{}` is not among the skills the model was trained on ({})",
                ds.dir.display(),
                s.name,
                file.skills.join(", ")
            );
        }
        if let Some(plugin) = registry.get(&s.name) {
            check_made_by(ds, &s.name, &s.version, plugin)?;
        }
    }
    Ok(())
}

/// Refuse demonstrations of `skill` made by a version (`ds_version`) that `plugin`'s does
/// not fit (`plugins::version_fits`: the same, or an earlier patch).
fn check_made_by(
    ds: &Dataset,
    skill: &str,
    ds_version: &str,
    plugin: &Plugin,
) -> anyhow::Result<()> {
    if !crate::plugins::version_fits(ds_version, plugin.version()) {
        anyhow::bail!(
            "{}: made by {skill} {ds_version}, but the loaded plugin is {}",
            ds.dir.display(),
            plugin.version()
        );
    }
    Ok(())
}

/// A temporary sibling of `out` for collected demonstrations, removed when dropped.
struct TempData(PathBuf);

impl Drop for TempData {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn run(req: &Request, mut tick: impl FnMut(&str, u64, u64) + Send) -> anyhow::Result<Summary> {
    let started = Instant::now();
    let file = backbone::read_model_file(req.model_dir)?;
    // A single head's `--skill` names its head, not a plugin.
    let plugin = if file.policy == PolicyKind::SingleHead.name() {
        None
    } else {
        Some(req.registry.get(req.skill).ok_or_else(|| {
            anyhow::anyhow!("--skill {}: {}", req.skill, req.registry.missing(req.skill))
        })?)
    };
    let catalogue = Catalogue::builtin();
    let task = req
        .task
        .map(|path| Task::load(path, &catalogue))
        .transpose()?;
    check(req, &file, plugin, task.as_ref())?;
    let (mut model, file) = backbone::load(req.model_dir, req.device)?;

    let (ds, dataset_note, temp) =
        demonstrations(req, task.as_ref(), plugin, &catalogue, &mut tick)?;
    // Where the demonstrations came from: the task file, else a dataset's own task (it may
    // be any task that runs the skill), else the skill's own sampler.
    let task_note = Some(match (req.task, &req.demos) {
        (Some(path), _) => path.display().to_string(),
        (None, Demos::Dataset(_)) => ds.manifest.task.clone(),
        (None, Demos::Collect { .. }) => format!("{} alone", req.skill),
    });
    let collect_secs = started.elapsed().as_secs_f64();
    let column = match plugin {
        Some(plugin) => Some(skill_column(&ds, req, plugin)?),
        None => {
            check_single_head_data(&ds, &file, req.registry)?;
            None
        }
    };
    let samples = load_samples_normalized(&ds, &model.config, Some(&file.normalization))?;
    drop(temp);

    tch::manual_seed(req.opts.seed as i64);
    let (head, progress) = parts_to_train(&mut model, req);
    let t_cache = Instant::now();
    let with_tokens = matches!(
        progress,
        ProgressTarget::Own(_) | ProgressTarget::Override(_)
    ) || model.heads[head].1.module.reads == backbone::HeadInput::Tokens;
    let cache = FeatureCache::build(&model, &samples, with_tokens, |done| {
        tick("cache", done as u64, samples.len() as u64)
    });
    let cache_secs = t_cache.elapsed().as_secs_f64();
    let t_train = Instant::now();
    let targets = Targets {
        head,
        progress,
        column: column.unwrap_or(0),
        every_skill: column.is_none(),
        train_head: !req.mode.keeps_head(),
    };
    let decay = file.training.chunk_decay;
    let losses = train_parts(
        &mut model,
        &samples,
        &cache,
        targets,
        &req.opts,
        decay,
        |s, _| tick("train", s + 1, req.opts.steps),
    )?;
    let train_secs = t_train.elapsed().as_secs_f64();

    let origin = Origin {
        made: match req.mode {
            Mode::Expand { .. } => Made::Expanded,
            Mode::Finetune { .. } => Made::Finetuned,
        },
        dataset: dataset_note,
        task: task_note,
        steps: req.opts.steps,
        seed: req.opts.seed,
        previous: None,
    };
    let out_file = updated_file(&file, &model, req, plugin, &samples, origin, progress);
    backbone::save_with(&model, &out_file, req.out, |tmp| {
        crate::train::write_loss_curve(tmp, &losses)?;
        // Its maps of sequences hold: the progress outputs are the source's or refined.
        crate::progss::SequenceMap::copy_all(req.model_dir, tmp)
    })?;
    Ok(Summary {
        samples: samples.len(),
        skill_samples: column.map_or(samples.len(), |c| samples.by_skill[c].len()),
        episodes: ds.manifest.episodes.len(),
        collect_secs,
        cache_secs,
        train_secs,
        losses,
        trained_progress: progress != ProgressTarget::Keep,
        trained_head: targets.train_head,
    })
}

/// The demonstrations of `req`: its dataset, or expert episodes of `task` (default: the
/// skill alone) collected into a temporary folder, removed when the guard returned drops;
/// and the note the model's file keeps of them.
fn demonstrations(
    req: &Request,
    task: Option<&Task>,
    plugin: Option<&Plugin>,
    catalogue: &Catalogue,
    tick: &mut (impl FnMut(&str, u64, u64) + Send),
) -> anyhow::Result<(Dataset, String, Option<TempData>)> {
    let (episodes, seed) = match &req.demos {
        Demos::Dataset(dir) => return Ok((Dataset::open(dir)?, dir.display().to_string(), None)),
        Demos::Collect { episodes, seed } => (*episodes, *seed),
    };
    let task = match (task, plugin) {
        (Some(task), _) => task.clone(),
        (None, Some(plugin)) => Task::solo(plugin),
        (None, None) => unreachable!("checked: a single head collects only from a task"),
    };
    let mut sequence = Vec::new();
    for name in &task.sequence {
        sequence.push(req.registry.get(name).ok_or_else(|| {
            anyhow::anyhow!(
                "task file {}: {}",
                task.path.display(),
                req.registry.missing(name)
            )
        })?);
    }
    let objects = task
        .objects
        .iter()
        .map(|n| {
            catalogue
                .get(n)
                .cloned()
                .map_err(|e| anyhow::anyhow!("{e}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let dir = crate::fsutil::sibling(req.out, "demos");
    let _ = std::fs::remove_dir_all(&dir);
    let guard = TempData(dir.clone());
    let done = std::sync::atomic::AtomicU64::new(0);
    let tick = std::sync::Mutex::new(tick);
    let collected = collect(
        &sequence,
        &task,
        &objects,
        CollectPlan {
            episodes,
            seed,
            obs_stride: 5,
            perturbation: DEMO_PERTURBATION,
            redo: 0.0,
            disturbances: Default::default(),
            shard: crate::shard::Shard::WHOLE,
            camera: req.camera,
        },
        &dir,
        || {
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            if let Ok(mut t) = tick.lock() {
                (*t)("collect", n, episodes);
            }
        },
    )?;
    let note = format!(
        "{} expert episodes from seed {seed} ({} kept), perturbed {}/{}",
        episodes, collected.kept, DEMO_PERTURBATION.rate, DEMO_PERTURBATION.max_offset
    );
    Ok((Dataset::open(&dir)?, note, Some(guard)))
}

/// The skill's column among the dataset's skills, whose demonstrations must be of the
/// plugin's version.
fn skill_column(ds: &Dataset, req: &Request, plugin: &Plugin) -> anyhow::Result<usize> {
    let column = ds
        .manifest
        .skills
        .iter()
        .position(|s| s.name == req.skill)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "{}: the dataset has no skill `{}`",
                ds.dir.display(),
                req.skill
            )
        })?;
    check_made_by(ds, req.skill, &ds.manifest.skills[column].version, plugin)?;
    Ok(column)
}

/// The head and the progress output `req` trains, the head added or reset first where
/// `req` asks.
fn parts_to_train(model: &mut Model, req: &Request) -> (usize, ProgressTarget) {
    let existing = model.head_index(req.skill);
    match (req.mode, existing) {
        (Mode::Expand { .. }, None) => {
            model.add_skill(req.skill);
            let own = model.progress_outputs.len() - 1;
            (model.heads.len() - 1, ProgressTarget::Own(own))
        }
        (Mode::Expand { .. }, Some(h)) => {
            model.reset_head(h);
            (h, progress_target(model, req.skill))
        }
        (Mode::Finetune { progress, .. }, Some(h)) => (
            h,
            match progress {
                ProgressRefinement::Keep => ProgressTarget::Keep,
                ProgressRefinement::Refine => progress_target(model, req.skill),
                ProgressRefinement::Own => {
                    model.add_progress_override(req.skill);
                    ProgressTarget::Override(model.progress_overrides.len() - 1)
                }
            },
        ),
        (Mode::Finetune { .. }, None) => unreachable!("checked above"),
    }
}

/// The progress output of a skill the model has: its own part, or its shared row.
fn progress_target(model: &Model, skill: &str) -> ProgressTarget {
    if let Some(i) = model.override_index(skill) {
        return ProgressTarget::Override(i);
    }
    match model.own_progress_index(skill) {
        Some(i) => ProgressTarget::Own(i),
        None => ProgressTarget::SharedRow(
            model
                .skills
                .iter()
                .position(|s| s == skill)
                .expect("a MuST head has a progress output"),
        ),
    }
}

/// `model.toml` of the new model: the source's, with the skill's records replaced.
fn updated_file(
    source: &ModelFile,
    model: &Model,
    req: &Request,
    plugin: Option<&Plugin>,
    samples: &crate::train::Samples,
    origin: Origin,
    progress: ProgressTarget,
) -> ModelFile {
    let mut file = source.clone();
    file.skills = model.skills.clone();
    let skill = req.skill.to_string();
    let with_previous = |previous: Option<Origin>| Origin {
        previous: match req.mode {
            Mode::Finetune { .. } => previous.map(Box::new),
            Mode::Expand { .. } => None,
        },
        ..origin.clone()
    };
    let head_origin = with_previous(source.head_origin(&skill));
    let Some(plugin) = plugin else {
        // A single head: its entry as it was (it records no one skill's version), a new
        // origin; it has no progress output or segment bounds of its own.
        let entry = file
            .heads
            .get_mut(&skill)
            .expect("checked: the single head's entry");
        entry.origin = Some(head_origin);
        return file;
    };
    // A kept head keeps its record: it is bit for bit the source's.
    if !req.mode.keeps_head() {
        file.heads.insert(
            skill.clone(),
            HeadEntry {
                backbone_fingerprint: source.backbone_fingerprint.clone(),
                skill_version: plugin.version().to_string(),
                origin: Some(head_origin),
                reads: Some(
                    model.heads[model.head_index(&skill).expect("trained above")]
                        .1
                        .module
                        .reads,
                ),
            },
        );
    }
    // Every skill gets its progress record written out, so the file says where each lives.
    for s in &model.skills {
        if file.progress.contains_key(s) {
            continue;
        }
        let part = if model.own_progress_index(s).is_some() {
            ProgressPart::Own
        } else if model.override_index(s).is_some() {
            ProgressPart::Override
        } else {
            ProgressPart::Shared
        };
        let origin = source
            .progress_origin(s)
            .unwrap_or_else(|| source.trained_origin());
        file.progress
            .insert(s.clone(), ProgressEntry { part, origin });
    }
    if progress != ProgressTarget::Keep {
        let part = match progress {
            ProgressTarget::Own(_) => ProgressPart::Own,
            ProgressTarget::Override(_) => ProgressPart::Override,
            _ => ProgressPart::Shared,
        };
        let origin = with_previous(source.progress_origin(&skill));
        file.progress
            .insert(skill.clone(), ProgressEntry { part, origin });
    }
    if let Mode::Expand { .. } = req.mode {
        let mut lp = file
            .closed_loop
            .clone()
            .unwrap_or_else(crate::episode::shipped_closed_loop);
        lp.skill_hysteresis.insert(skill.clone(), req.hysteresis);
        file.closed_loop = Some(lp);
    }
    if let Some(bounds) = samples.segment_bounds.get(&skill) {
        file.segment_bounds.insert(skill.clone(), bounds.clone());
    }
    file
}
