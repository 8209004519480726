//! A trained model bound to a task's skills: its heads paired with the plugins (each
//! checked against the chunk shape and skill version it was trained for), and the closed
//! loop's settings (the model's own, with a user's flags on top) checked and set on ProGSS.

use std::path::Path;

use engine::{ModelFile, PolicyKind};

use super::{LoadedModel, ModelPolicy, PROPRIO_DIM};
use crate::plugins::Plugin;
use crate::progss::Selector;

/// How the closed loop runs a model (the `eval` flags of the same names).
#[derive(Clone, Debug, PartialEq)]
pub struct LoopSettings {
    /// Control steps between inferences.
    pub infer_every: usize,
    /// Temporal ensembling's decay, or `None` for plain chunks.
    pub ensemble: Option<f32>,
    /// ProGSS hysteresis; 0 is the paper's rule.
    pub hysteresis: f32,
    /// Termination thresholds θ that replace the plugins' own for this run, by skill name.
    pub thresholds: Vec<(String, f32)>,
    /// ProGSS hysteresis of single skills, by skill name (larger than `hysteresis`).
    pub skill_hysteresis: Vec<(String, f32)>,
    /// How the model is run (`--control`; absent: as its heads were made for).
    pub control: Option<Control>,
    /// The most steps a waypoint is held, where the model's heads give whole skills
    /// (`must open-loop`).
    pub open_loop: Option<usize>,
    /// Closed loop, MuST: steps of standing ρ at the workspace's edge before the stall
    /// watchdog rewinds the tool (`None`: never).
    pub rewind_after: Option<u64>,
    /// ProGSS: looks in a row a done skill's ρ must read under its lowered θ before it is
    /// taken up again (1: the paper's rule).
    pub redo_after: usize,
}

/// How a model is run (`eval --control`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Control {
    /// Look every `--infer-every` steps and run the newest chunk (a model's heads as
    /// `must train` and `must expand` make them).
    ClosedLoop,
    /// Look once when ProGSS activates a skill and run the skill's whole trajectory without
    /// looking again (heads made by `must open-loop`).
    OpenLoop,
}

/// Chunk interval of the shipped models, and of any model that records none: a new chunk
/// every 10 steps measured far better than every 50 (README, "Results").
pub const SHIPPED_INFER_EVERY: usize = 10;

/// ProGSS hysteresis of the models trained now: the paper's rule (0), a skill before the
/// running one taken up again as soon as its ρ falls below θ. The shipped models are
/// trained on disturbances, and a world change does not always drop the undone skill's ρ
/// far: after a drop ρ_pick reads 0.85–0.95 (the frames look like a pick's last ones), after
/// a nudge ρ_push about 0.6. At 0.4 ProGSS passed both by (drop 14/40, nudge 35/40 on the
/// tuning seeds; at 0: 35/40, 36/40, undisturbed 40/40 at both; docs/experiments.md). A
/// margin was measured to help a four-box model that handed control back and forth (65% of
/// 80 tuning episodes at 0, 86% at 0.4); `--hysteresis` and a model's recorded setting
/// still give one, and a skill added by `must expand` keeps its own margin.
pub const SHIPPED_HYSTERESIS: f32 = 0.0;

/// Steps of standing ρ, the tool at the workspace's edge, after which the closed loop
/// rewinds the tool to where the chosen skill was taken over (`episode::watchdog`). On the
/// tuning seeds it took nudges from 108 to 114 of 118 completed, with drops (104 of 120)
/// and undisturbed episodes (118 of 120) unchanged (docs/experiments.md).
pub const SHIPPED_REWIND_AFTER: u64 = 300;

/// Looks in a row a done skill's ρ must read under its lowered θ before ProGSS takes it up
/// again (`--redo-after`; 1 is the paper's rule), with a fall of [`crate::progss::UNDONE_BELOW`]
/// and the first [`crate::progss::REDO_GRACE_LOOKS`] looks of a skill still taken at once. At 5
/// it lifted three MuST draws from 445 to 464 of 480 held-out episodes (from 330 to 346 of
/// 360 tuning ones, from 208 to 222 of 240 fresh ones) with the disturbed episodes level
/// (docs/experiments.md, "The closed loop and ProGSS").
pub const SHIPPED_REDO_AFTER: usize = 5;

/// The stall watchdog's window for `--rewind-after` (`None`: the flag not given, the
/// shipped window; 0: no watchdog).
pub fn rewind_window(flag: Option<u64>) -> Option<u64> {
    match flag {
        Some(0) => None,
        Some(n) => Some(n),
        None => Some(SHIPPED_REWIND_AFTER),
    }
}

/// The closed-loop settings a model trained now ships with, and that a model recording
/// none runs with: a chunk every [`SHIPPED_INFER_EVERY`] steps, ProGSS with
/// [`SHIPPED_HYSTERESIS`].
pub fn shipped_closed_loop() -> engine::ClosedLoopDefaults {
    engine::ClosedLoopDefaults {
        infer_every: SHIPPED_INFER_EVERY,
        hysteresis: SHIPPED_HYSTERESIS,
        ensemble: None,
        thresholds: Default::default(),
        skill_hysteresis: Default::default(),
    }
}

/// Closed-loop flags a user gave; each one absent falls back to the model's own setting.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoopOverrides {
    pub infer_every: Option<usize>,
    pub ensemble: Option<f32>,
    pub hysteresis: Option<f32>,
    pub thresholds: Vec<(String, f32)>,
    pub skill_hysteresis: Vec<(String, f32)>,
    pub control: Option<Control>,
    /// `--rewind-after`: 0 switches the watchdog off.
    pub rewind_after: Option<u64>,
    /// `--redo-after`: looks in a row before a done skill is taken up again.
    pub redo_after: Option<usize>,
}

impl LoopSettings {
    /// The settings `file`'s model was shipped with, with `flags` on top.
    pub fn resolve(file: &ModelFile, flags: &LoopOverrides) -> LoopSettings {
        let shipped = file.closed_loop.clone().unwrap_or_else(shipped_closed_loop);
        let mut thresholds: Vec<(String, f32)> = shipped.thresholds.into_iter().collect();
        thresholds.extend(flags.thresholds.iter().cloned());
        let mut skill_hysteresis: Vec<(String, f32)> =
            shipped.skill_hysteresis.into_iter().collect();
        skill_hysteresis.extend(flags.skill_hysteresis.iter().cloned());
        LoopSettings {
            infer_every: flags.infer_every.unwrap_or(shipped.infer_every),
            ensemble: flags.ensemble.or(shipped.ensemble),
            hysteresis: flags.hysteresis.unwrap_or(shipped.hysteresis),
            thresholds,
            skill_hysteresis,
            control: flags.control,
            open_loop: file.open_loop.map(|o| o.waypoint_hold),
            rewind_after: rewind_window(flags.rewind_after),
            redo_after: flags.redo_after.unwrap_or(SHIPPED_REDO_AFTER),
        }
    }
}

/// Check that the model and the plugins fit the task, and bind them.
/// A head runs only for the plugin it was trained for: the chunk shape the plugin declares
/// must be the model's, and the plugin must be at the version whose demonstrations
/// trained the head, or a later patch of it (a changed expert or success test makes a head
/// stale; a patch only adds starts: `plugins::version_fits`).
fn check_head(file: &ModelFile, dir: &Path, p: &Plugin, model: &LoadedModel) -> anyhow::Result<()> {
    p.check_head_shape(
        [model.config.chunk_len, model.config.action_dim],
        &dir.display().to_string(),
    )?;
    if let Some(entry) = file.heads.get(p.name())
        && !entry.skill_version.is_empty()
        && !crate::plugins::version_fits(&entry.skill_version, p.version())
    {
        anyhow::bail!(
            "{}: the head of `{}` was trained on version {} of the skill, but the plugin is version {}; finetune it against this version (must finetune --skill {}) or load the plugin it was trained with",
            dir.display(),
            p.name(),
            entry.skill_version,
            p.version(),
            p.name()
        );
    }
    Ok(())
}

/// `model` (from `dir`) bound to `sequence`, whose plugins are among `all_plugins`, run
/// with `settings`.
pub fn bind<'a>(
    model: &'a LoadedModel,
    dir: &Path,
    sequence: &[&Plugin],
    all_plugins: &[Plugin],
    settings: LoopSettings,
) -> anyhow::Result<ModelPolicy<'a>> {
    check_settings(model, dir, sequence, &settings)?;
    let LoopSettings {
        infer_every,
        ensemble,
        hysteresis,
        thresholds,
        skill_hysteresis,
        open_loop,
        rewind_after,
        redo_after,
        ..
    } = settings;
    // A skill not in this task's sequence keeps no margin here (it cannot be chosen).
    let margin_of = |p: &Plugin| {
        skill_hysteresis
            .iter()
            .rev()
            .find(|(s, _)| s == p.name())
            .map_or(hysteresis, |&(_, m)| m)
    };
    let theta_of = |p: &Plugin| {
        thresholds
            .iter()
            .rev()
            .find(|(s, _)| s == p.name())
            .map_or(p.descriptor.threshold, |&(_, t)| t)
    };
    let (heads, columns) = heads_of(model, dir, sequence, all_plugins)?;
    let segment_bounds = segment_bounds(model, dir, sequence)?;
    Ok(ModelPolicy {
        model,
        normalization: &model.file.normalization,
        heads,
        progress_columns: columns,
        selector: Selector::new(sequence.iter().map(|p| theta_of(p)).collect(), hysteresis)
            .with_margins(sequence.iter().map(|p| margin_of(p)).collect())
            .with_segments(segment_bounds)
            .with_redo_after(redo_after),
        infer_every,
        ensemble,
        goal_mode: crate::task::GoalMode::Language,
        // ρ is MuST's.
        rewind_after: rewind_after.filter(|_| model.kind == PolicyKind::Must),
        open_loop,
    })
}

/// Refuse settings `model` cannot run with, naming the flag.
fn check_settings(
    model: &LoadedModel,
    dir: &Path,
    sequence: &[&Plugin],
    settings: &LoopSettings,
) -> anyhow::Result<()> {
    let &LoopSettings {
        infer_every,
        ensemble,
        hysteresis,
        ..
    } = settings;
    if model.config.proprio_dim != PROPRIO_DIM as i64 {
        anyhow::bail!(
            "{}: the model reads {} proprio features, this host's cell gives {PROPRIO_DIM} (a model from an older cell; retrain it)",
            dir.display(),
            model.config.proprio_dim
        );
    }
    if infer_every == 0 || infer_every as i64 > model.config.chunk_len {
        anyhow::bail!(
            "--infer-every must be between 1 and the model's chunk length {}",
            model.config.chunk_len
        );
    }
    match (settings.control, settings.open_loop) {
        (Some(Control::OpenLoop), None) => anyhow::bail!(
            "{}: --control open-loop: the model's heads give chunks, not whole skills; make an open-loop copy with `must open-loop --model {} --data DATASET --out DIR`",
            dir.display(),
            dir.display()
        ),
        (Some(Control::ClosedLoop), Some(_)) => anyhow::bail!(
            "{}: --control closed-loop: the model's heads give whole skills (made by `must open-loop`); run the closed-loop model it came from",
            dir.display()
        ),
        (_, Some(_)) if ensemble.is_some() => {
            anyhow::bail!("--ensemble: an open-loop model runs one trajectory at a time")
        }
        _ => {}
    }
    if let Some(d) = ensemble.filter(|d| !d.is_finite() || *d < 0.0) {
        anyhow::bail!("--ensemble {d}: the decay must be a finite number ≥ 0");
    }
    if !(0.0..=1.0).contains(&hysteresis) {
        anyhow::bail!("--hysteresis {hysteresis}: must be between 0 and 1");
    }
    for (skill, theta) in &settings.thresholds {
        if !sequence.iter().any(|p| p.name() == skill) {
            anyhow::bail!("--threshold {skill}={theta}: `{skill}` is not in the task's sequence");
        }
        if !(*theta > 0.0 && *theta <= 1.0) {
            anyhow::bail!("--threshold {skill}={theta}: θ must be in (0, 1]");
        }
    }
    for (skill, margin) in &settings.skill_hysteresis {
        if !(0.0..=1.0).contains(margin) {
            anyhow::bail!("--skill-hysteresis {skill}={margin}: must be between 0 and 1");
        }
    }
    Ok(())
}

/// For each skill of `sequence`, the head that acts for it and its row of the progress
/// output; every head of a MuST model must have its plugin among `all_plugins`.
fn heads_of(
    model: &LoadedModel,
    dir: &Path,
    sequence: &[&Plugin],
    all_plugins: &[Plugin],
) -> anyhow::Result<(Vec<usize>, Vec<usize>)> {
    if model.kind == PolicyKind::Must {
        for head in &model.heads {
            if !all_plugins.iter().any(|p| p.name() == head) {
                anyhow::bail!(
                    "{}: the model has a head for skill `{head}`, but no plugin provides it",
                    dir.display()
                );
            }
        }
    }
    let mut heads = Vec::new();
    let mut columns = Vec::new();
    for p in sequence {
        match model.kind {
            PolicyKind::Must => {
                let h = model.head_index(p.name()).ok_or_else(|| {
                    anyhow::anyhow!("{}: skill `{}` is untrained in this model (no head); train or expand it first", dir.display(), p.name())
                })?;
                check_head(&model.file, dir, p, model)?;
                heads.push(h);
                columns.push(
                    model
                        .skills
                        .iter()
                        .position(|s| s == p.name())
                        .expect("every MuST head has a progress row"),
                );
            }
            PolicyKind::SingleHead => {
                heads.push(0);
                columns.push(0);
            }
        }
    }
    Ok((heads, columns))
}

/// Each skill's segment bounds in the model's file (empty: none), as many as its plugin
/// has segments.
fn segment_bounds(
    model: &LoadedModel,
    dir: &Path,
    sequence: &[&Plugin],
) -> anyhow::Result<Vec<Vec<f32>>> {
    let mut segment_bounds = Vec::new();
    for p in sequence {
        let bounds = model
            .file
            .segment_bounds
            .get(p.name())
            .cloned()
            .unwrap_or_default();
        let segments = p.descriptor.segments.len();
        if !bounds.is_empty() && bounds.len() != segments {
            anyhow::bail!(
                "{}: segment_bounds.{} has {} bounds, but the plugin `{}` has {segments} segments",
                dir.join(engine::file::MODEL_FILE).display(),
                p.name(),
                bounds.len(),
                p.name()
            );
        }
        segment_bounds.push(bounds);
    }
    Ok(segment_bounds)
}
