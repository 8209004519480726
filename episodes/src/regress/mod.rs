//! Per-skill regression (`must regress`): each trained skill alone, closed loop with its
//! own head, from its own scene sampler and from recorded hand-overs, against the floor its
//! plugin declares and, given an earlier model, against that model's success on the same
//! episodes.

mod report;
mod suites;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use self::report::{Against, FORGETTING_P, RegressReport, SkillVerdict};
use self::suites::{Suites, check_against};
use crate::cell::{CameraNoise, Catalogue, ObjectKind};
use crate::device::Device;
use crate::episode::{Engine, LoadedModel};
use crate::episode::{LoopOverrides, LoopSettings};
use crate::eval::PlannedEpisode;
use crate::eval::log::EpisodeLog;
use crate::fsutil::{create_dir, write_atomic};
use crate::plugins::{Plugin, Registry};
use crate::shard::Shard;

/// What one `regress` run checks, and where.
pub struct Request {
    /// The trained model.
    pub model: PathBuf,
    /// Skills to check (empty: every skill the model has a head for).
    pub skills: Vec<String>,
    /// Episodes per skill (`None`: the episodes its plugin's floor asks for).
    pub episodes: Option<u32>,
    pub seed: u64,
    pub shard: Shard,
    pub camera: CameraNoise,
    /// Recorded hand-overs (`eval` folders or their `handovers.jsonl`) each suite replays.
    pub starts: Vec<PathBuf>,
    /// An earlier model of the same backbone to compare with.
    pub against: Option<PathBuf>,
    /// Folder for `report.json` and the episode logs.
    pub out: Option<PathBuf>,
    pub resume: bool,
    pub batch: usize,
    pub device: Device,
    /// The engine, resolved for `device`.
    pub engine: Engine,
}

/// A finished run: its report (written to `out`, where given) and the episodes lost to
/// plugin faults.
pub struct Regressed {
    pub report: RegressReport,
    pub faults: usize,
}

/// Each suite: the skill, its plugin and its episodes (sampled, then replays).
type Suite<'r> = (&'r String, &'r Plugin, u32);

/// Run `request` with the plugins of `registry`.
pub fn run(request: &Request, registry: &Registry) -> anyhow::Result<Regressed> {
    let r = request;
    crate::device::init_threads();
    let model = LoadedModel::load(&r.model, r.device, r.engine)?;
    if model.kind != engine::PolicyKind::Must {
        anyhow::bail!(
            "{}: a {} model has no per-skill heads to regress",
            r.model.display(),
            model.kind.name()
        );
    }
    let skills: Vec<String> = if r.skills.is_empty() {
        model.heads.clone()
    } else {
        r.skills.clone()
    };
    let catalogue = Catalogue::builtin();
    let object = catalogue
        .get("long-box")
        .cloned()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let settings = LoopSettings::resolve(&model.file, &LoopOverrides::default());
    let mut suites = suites_of(r, registry, &model, &skills)?;
    let starts = replays(r, &catalogue, &mut suites)?;
    check_request(r)?;
    let total: usize = suites.iter().map(|s| s.2 as usize).sum();
    let run = Suites {
        suites: &suites,
        starts: &starts,
        part: r.shard.range(total),
        registry,
        object: &object,
        seed: r.seed,
        camera: r.camera,
        batch: r.batch,
        settings: &settings,
    };
    let log = open_log(r, &suites, &r.model, &model.file, "regress")?;
    let (mut verdicts, mut faults) = run.run(&model, &r.model, log.as_ref())?;
    if let Some(old_dir) = &r.against {
        let old = LoadedModel::load(old_dir, r.device, r.engine)?;
        check_against(&model, &r.model, &old, old_dir, &suites)?;
        let log = open_log(r, &suites, old_dir, &old.file, "regress-against")?;
        // The old model runs the suites of the skills it has.
        let shared: Vec<_> = suites
            .iter()
            .filter(|(name, _, _)| old.head_index(name).is_some())
            .copied()
            .collect();
        let old_run = Suites {
            suites: &shared,
            ..run.clone()
        };
        let (old_verdicts, old_faults) = old_run.run(&old, old_dir, log.as_ref())?;
        faults += old_faults;
        let label = old_dir.display().to_string();
        verdicts = verdicts
            .into_iter()
            .map(|(name, v)| match old_verdicts.get(&name) {
                Some(o) => (name, v.against(&label, o)),
                None => (name, v),
            })
            .collect();
    }
    let report = RegressReport {
        model: r.model.display().to_string(),
        seed: r.seed,
        skills: verdicts,
        shard: (!r.shard.is_whole()).then_some(r.shard),
        camera_noise: (!r.camera.is_exact()).then(|| r.camera.to_string()),
    };
    if let Some(out) = &r.out {
        create_dir(out)?;
        write_atomic(
            &out.join("report.json"),
            serde_json::to_string_pretty(&report)?.as_bytes(),
        )?;
    }
    Ok(Regressed { report, faults })
}

/// Every skill's suite, in order (a shard runs its part of them all), with the episodes its
/// plugin's floor asks for unless the request says.
fn suites_of<'r>(
    r: &Request,
    registry: &'r Registry,
    model: &LoadedModel,
    skills: &'r [String],
) -> anyhow::Result<Vec<Suite<'r>>> {
    let mut suites = Vec::new();
    for name in skills {
        let plugin = registry
            .get(name)
            .ok_or_else(|| anyhow::anyhow!("--skill {name}: {}", registry.missing(name)))?;
        if model.head_index(name).is_none() {
            anyhow::bail!(
                "--skill {name}: {} has no head for it (expand it first)",
                r.model.display()
            );
        }
        let n = r
            .episodes
            .unwrap_or(plugin.descriptor.regression.episodes)
            .max(1);
        suites.push((name, plugin, n));
    }
    Ok(suites)
}

/// Per skill, the recorded hand-overs its suite replays after its sampled episodes, as
/// planned episodes (made once, for every model of the run); each suite grows by its own.
fn replays(
    r: &Request,
    catalogue: &Catalogue,
    suites: &mut [Suite],
) -> anyhow::Result<BTreeMap<String, Vec<PlannedEpisode>>> {
    let mut recorded = Vec::new();
    for path in &r.starts {
        recorded.extend(crate::episode::handover::read(path)?);
    }
    let mut starts = BTreeMap::new();
    for suite in suites {
        let name = suite.0;
        let mine: Vec<_> = recorded.iter().filter(|h| &h.skill == name).collect();
        if !r.starts.is_empty() && mine.is_empty() {
            eprintln!(
                "--starts: no recorded hand-over to `{name}`; its suite runs its sampler's episodes alone"
            );
        }
        let planned = mine
            .iter()
            .cycle()
            .take(suite.2 as usize)
            .enumerate()
            .map(|(i, h)| {
                let object: ObjectKind = catalogue
                    .get(&h.object)
                    .cloned()
                    .map_err(|e| anyhow::anyhow!("--starts: a hand-over to `{name}`: {e}"))?;
                // Checked when the file was read.
                let scene = h.scene().map_err(|e| anyhow::anyhow!("--starts: {e}"))?;
                let seed = r.seed ^ 0x5EED_0A0E;
                Ok(PlannedEpisode {
                    seed: crate::eval::episode_seed(seed, &h.object, scene.goal, i as u64),
                    object,
                    goal: scene.goal,
                    scene: Some(scene),
                    disturbance: None,
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        suite.2 += planned.len() as u32;
        starts.insert(name.clone(), planned);
    }
    Ok(starts)
}

/// The request's options that do not go together.
fn check_request(r: &Request) -> anyhow::Result<()> {
    if !r.shard.is_whole() && r.out.is_none() {
        anyhow::bail!(
            "--shard needs --out: a shard's verdict is made by `must merge` over the parts' reports"
        );
    }
    if r.against.is_some() && !r.shard.is_whole() {
        anyhow::bail!("--against compares whole runs; it cannot be given with --shard");
    }
    if r.resume && r.out.is_none() {
        anyhow::bail!("--resume needs --out: the episode log it continues is kept there");
    }
    if let Some(out) = &r.out {
        crate::eval::log::refuse_earlier_run(out, r.resume)?;
    }
    Ok(())
}

/// The episode log of model `dir` (with `--out`), each episode logged as it finishes, for
/// `--resume`; the old model of `--against` has a log of its own.
fn open_log(
    r: &Request,
    suites: &[Suite],
    dir: &Path,
    file: &engine::ModelFile,
    name: &str,
) -> anyhow::Result<Option<EpisodeLog>> {
    let Some(out) = &r.out else {
        return Ok(None);
    };
    let run = serde_json::json!({
        "command": "regress",
        "model": dir.display().to_string(),
        "model_file": serde_json::to_value(file)?,
        "suites": suites.iter().map(|(n, _, k)| format!("{n}:{k}")).collect::<Vec<_>>(),
        "seed": r.seed,
        "batch": r.batch,
        "inference": r.engine.name(),
        "shard": r.shard.to_string(),
        "camera_noise": r.camera.to_string(),
    });
    EpisodeLog::open(&out.join(format!("episodes/{name}.jsonl")), run, r.resume).map(Some)
}
