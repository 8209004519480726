//! `must open-loop`: retrain a model's action heads, its backbone and progress head frozen,
//! to give each skill's whole trajectory from one look (the paper's physical experiments,
//! §V-D: the robot looks once, runs the selected skill's trajectory to its end, and looks
//! again). A head keeps its shape: its rows become the rest of the skill's demonstrated
//! path from the look, spaced evenly along the path (`train::samples::path_rows`), instead
//! of the next `chunk_len` steps; the episode runs them as waypoints
//! (`episode::trajectory`). Each head starts from its closed-loop weights.

use std::path::{Path, PathBuf};
use std::time::Instant;

use backbone::{HeadInput, Made, ModelFile, OpenLoop, Origin, PolicyKind};

use super::{FeatureCache, FrozenOptions, ProgressTarget, Targets, train_parts};
use crate::dataset::Dataset;
use crate::train::LossPoint;

/// The most control steps a waypoint is held while the tool has not reached it (a target
/// the tool cannot reach: into the object it grips, past the wall it pushes against).
pub const WAYPOINT_HOLD: usize = 10;
/// Optimiser steps per head, and the peak rate (the heads start from their closed-loop
/// weights).
pub const OPEN_LOOP_STEPS: u64 = 2000;
pub const OPEN_LOOP_LR: f64 = 1e-3;

/// One `must open-loop` run.
pub struct Request<'a> {
    pub model_dir: &'a Path,
    /// Datasets made by `must collect`: each head learns from the first that holds its skill.
    pub data: &'a [PathBuf],
    pub out: &'a Path,
    pub opts: FrozenOptions,
    pub device: tch::Device,
}

/// What one head's training did.
pub struct HeadSummary {
    pub head: String,
    pub dataset: PathBuf,
    pub samples: usize,
    /// Mean action L1 of the first and the last 50 steps.
    pub first_loss: f64,
    pub last_loss: f64,
}

pub struct Summary {
    pub heads: Vec<HeadSummary>,
    pub load_secs: f64,
    pub cache_secs: f64,
    pub train_secs: f64,
}

/// Refuse what cannot be done, in one line naming the file or value.
fn check(req: &Request, file: &ModelFile) -> anyhow::Result<()> {
    if file.open_loop.is_some() {
        anyhow::bail!(
            "{}: the model already gives whole skills (it was made by `must open-loop`); give the closed-loop model it came from",
            req.model_dir.display()
        );
    }
    if req.data.is_empty() {
        anyhow::bail!("--data: give at least one dataset made by `must collect`");
    }
    if req.out.exists() {
        anyhow::bail!(
            "{} already exists; choose another --out or remove it",
            req.out.display()
        );
    }
    Ok(())
}

/// The dataset column each head learns from: per head, the first dataset holding its skill
/// (a single head: the first dataset, every skill) made by the plugin version the head was
/// trained on.
fn sources(
    req: &Request,
    file: &ModelFile,
    kind: PolicyKind,
    datasets: &[Dataset],
) -> anyhow::Result<Vec<(usize, Option<usize>)>> {
    let heads = file.head_names(kind);
    let mut out = Vec::new();
    for head in &heads {
        if kind == PolicyKind::SingleHead {
            out.push((0, None));
            continue;
        }
        let version = file
            .heads
            .get(head)
            .map(|e| e.skill_version.as_str())
            .unwrap_or_default();
        let found = datasets.iter().enumerate().find_map(|(d, ds)| {
            let c = ds.manifest.skills.iter().position(|s| &s.name == head)?;
            Some((d, c, &ds.manifest.skills[c].version))
        });
        let Some((d, c, ds_version)) = found else {
            anyhow::bail!(
                "{}: skill `{head}` has no demonstrations in the --data given (add a dataset of a task that runs it)",
                req.model_dir.display()
            );
        };
        // One a later patch of the other: the same demonstrations where both have them.
        let fits = crate::plugins::version_fits(version, ds_version)
            || crate::plugins::version_fits(ds_version, version);
        if !version.is_empty() && !fits {
            anyhow::bail!(
                "{}: made by {head} {ds_version}, but the model's head was trained on {version}",
                datasets[d].dir.display()
            );
        }
        out.push((d, Some(c)));
    }
    Ok(out)
}

pub fn run(req: &Request, mut tick: impl FnMut(&str, u64, u64)) -> anyhow::Result<Summary> {
    let file = backbone::read_model_file(req.model_dir)?;
    check(req, &file)?;
    let kind = file.kind(&req.model_dir.join(backbone::engine::file::MODEL_FILE))?;
    let datasets = req
        .data
        .iter()
        .map(|d| Dataset::open(d))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let sources = sources(req, &file, kind, &datasets)?;
    let (mut model, file) = backbone::load(req.model_dir, req.device)?;
    tch::manual_seed(req.opts.seed as i64);
    let (mut load_secs, mut cache_secs, mut train_secs) = (0.0, 0.0, 0.0);
    let mut heads = Vec::new();
    let mut losses: Vec<LossPoint> = Vec::new();
    let mut out_file = file.clone();
    for (d, ds) in datasets.iter().enumerate() {
        let mine: Vec<usize> = (0..sources.len()).filter(|&h| sources[h].0 == d).collect();
        if mine.is_empty() {
            continue;
        }
        let t = Instant::now();
        let samples = crate::train::load_trajectories(ds, &model.config, &file.normalization)?;
        load_secs += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let with_tokens = mine
            .iter()
            .any(|&h| model.heads[h].1.module.reads == HeadInput::Tokens);
        let cache = FeatureCache::build(&model, &samples, with_tokens, |done| {
            tick("cache", done as u64, samples.len() as u64)
        });
        cache_secs += t.elapsed().as_secs_f64();
        for h in mine {
            let name = model.heads[h].0.clone();
            let column = sources[h].1;
            let t = Instant::now();
            let stage = format!("train {name}");
            let trained = train_parts(
                &mut model,
                &samples,
                &cache,
                Targets {
                    head: h,
                    progress: ProgressTarget::Keep,
                    column: column.unwrap_or(0),
                    every_skill: column.is_none(),
                    train_head: true,
                },
                &req.opts,
                // The whole trajectory runs unobserved: every row weighs the same.
                None,
                |s, _| tick(&stage, s + 1, req.opts.steps),
            )?;
            train_secs += t.elapsed().as_secs_f64();
            let mean =
                |p: &[LossPoint]| p.iter().map(|p| p.action).sum::<f64>() / p.len().max(1) as f64;
            heads.push(HeadSummary {
                head: name.clone(),
                dataset: ds.dir.clone(),
                samples: match column {
                    Some(c) => samples.by_skill[c].len(),
                    None => samples.len(),
                },
                first_loss: mean(&trained[..trained.len().min(50)]),
                last_loss: mean(&trained[trained.len().saturating_sub(50)..]),
            });
            let offset = losses.len() as u64;
            losses.extend(trained.into_iter().map(|p| LossPoint {
                step: p.step + offset,
                ..p
            }));
            let entry = out_file
                .heads
                .get_mut(&name)
                .expect("every head has an entry");
            entry.origin = Some(Origin {
                made: Made::OpenLoop,
                dataset: ds.dir.display().to_string(),
                task: Some(ds.manifest.task.clone()),
                steps: req.opts.steps,
                seed: req.opts.seed,
                previous: file.head_origin(&name).map(Box::new),
            });
        }
    }
    out_file.open_loop = Some(OpenLoop {
        waypoint_hold: WAYPOINT_HOLD,
    });
    backbone::save_with(&model, &out_file, req.out, |tmp| {
        crate::train::write_loss_curve(tmp, &losses)?;
        // Its maps of sequences hold: the progress outputs are the source's or refined.
        crate::progss::SequenceMap::copy_all(req.model_dir, tmp)
    })?;
    Ok(Summary {
        heads,
        load_secs,
        cache_secs,
        train_secs,
    })
}
