//! `must regress`: each trained skill alone, closed loop with its own head, from its own
//! scene sampler, against the regression floor its plugin declares.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use serde::{Deserialize, Serialize};

use super::PluginArgs;
use super::eval::progress_bar;
use crate::cell::Catalogue;
use crate::episode::LoadedModel;
use crate::eval::log::{EpisodeLog, Logged};
use crate::eval::model::{LoopOverrides, LoopSettings, bind};
use crate::eval::{EpisodeEntry, PlannedEpisode};
use crate::fsutil::{create_dir, write_atomic};
use crate::task::Task;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The trained model.
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Skills to check (default: every skill the model has a head for); repeatable.
    #[arg(long = "skill", value_name = "NAME")]
    pub skills: Vec<String>,
    /// Episodes per skill (default: the episodes its plugin's regression floor asks for).
    #[arg(long, value_parser = super::numbers::episodes::<u32>)]
    pub episodes: Option<u32>,
    /// Seed of the run; each episode's seed is derived from it.
    #[arg(long, default_value_t = 2000)]
    pub seed: u64,
    /// Run only part I of N (from 0) of the episodes (all skills' suites, in order); the
    /// verdict is `must merge`'s, over the parts' reports.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::shard::Shard>,
    #[command(flatten)]
    pub camera: super::CameraArgs,
    /// Also start each skill from where it really took over in recorded task episodes:
    /// an `eval` output folder or its `handovers.jsonl` (repeatable). Each skill's suite
    /// then runs its sampler's episodes and as many hand-overs to it again (cycling through
    /// them, in file order), and its verdict is over both.
    #[arg(long = "starts", value_name = "PATH")]
    pub starts: Vec<PathBuf>,
    /// An earlier model of the same backbone (e.g. the one `expand` or `finetune` started
    /// from): run it on the same episodes, and fail a skill whose success is significantly
    /// below that model's (one-sided Fisher exact test, p < 0.05), whatever its floor.
    #[arg(long, value_name = "OLD_MODEL")]
    pub against: Option<PathBuf>,
    /// Folder for report.json (default: none written).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Continue a run that was stopped: keep the episodes its `--out` folder's episode log
    /// holds and run the rest.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub batch: super::BatchArgs,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

/// One skill's verdict.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SkillVerdict {
    pub episodes: u32,
    pub successes: u32,
    pub rate: f32,
    pub floor: f32,
    pub passed: bool,
    /// Why each failed episode failed, by its seed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub failures: Vec<String>,
    /// The Wilson 95% interval of `rate`.
    #[serde(default)]
    pub interval: [f64; 2],
    /// Of `episodes` and `successes`, those started from recorded hand-overs (`--starts`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub handover_episodes: u32,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub handover_successes: u32,
    /// `--against`: the old model on the same episodes, and whether this one is worse.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub against: Option<Against>,
}

/// A skill's suite run by the old model of `--against`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Against {
    pub model: String,
    pub successes: u32,
    pub episodes: u32,
    /// One-sided Fisher exact test that this model's success is below the old one's.
    pub p: f64,
    /// p < 0.05: the skill was forgotten (the verdict fails).
    pub worse: bool,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

/// The significance level of `--against`.
pub const FORGETTING_P: f64 = 0.05;

impl SkillVerdict {
    fn new(episodes: u32, successes: u32, floor: f32, failures: Vec<String>) -> SkillVerdict {
        let rate = if episodes == 0 {
            0.0
        } else {
            successes as f32 / episodes as f32
        };
        SkillVerdict {
            episodes,
            successes,
            rate,
            floor,
            passed: rate >= floor,
            failures,
            interval: crate::eval::stats::wilson(successes as usize, episodes as usize),
            handover_episodes: 0,
            handover_successes: 0,
            against: None,
        }
    }

    /// Say how many of the episodes and successes started from recorded hand-overs.
    fn with_handovers(mut self, episodes: u32, successes: u32) -> SkillVerdict {
        self.handover_episodes = episodes;
        self.handover_successes = successes;
        self
    }

    /// Compare with the old model's run of the same episodes: fail when significantly worse.
    fn against(mut self, model: &str, old: &SkillVerdict) -> SkillVerdict {
        let p = crate::eval::stats::fisher_less(
            self.successes as usize,
            self.episodes as usize,
            old.successes as usize,
            old.episodes as usize,
        );
        let worse = p < FORGETTING_P;
        self.passed &= !worse;
        self.against = Some(Against {
            model: model.to_string(),
            successes: old.successes,
            episodes: old.episodes,
            p,
            worse,
        });
        self
    }
}

/// `report.json` of `must regress`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RegressReport {
    pub model: String,
    pub seed: u64,
    pub skills: BTreeMap<String, SkillVerdict>,
    /// The `--camera-noise` the episodes ran under (absent: the exact camera).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_noise: Option<String>,
    /// Which part of a sharded run this is; its verdicts count only its own episodes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<crate::shard::Shard>,
}

impl RegressReport {
    /// The whole run's report from its shards' (`name` each, for errors): each skill's
    /// episodes, successes and failures summed in shard order, its verdict recomputed.
    pub fn merge(parts: &[(RegressReport, String)]) -> anyhow::Result<RegressReport> {
        let shards = parts
            .iter()
            .map(|(r, name)| {
                let s = r.shard.ok_or_else(|| {
                    anyhow::anyhow!("{name}: a whole run's report, not a shard's (`regress --shard I/N` makes shards)")
                })?;
                Ok((s, name.clone()))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let order = crate::shard::complete_set(&shards)?;
        let (first, first_name) = &parts[order[0]];
        // Per skill, summed over the parts: episodes, successes, floor, failures, and the
        // hand-over episodes and successes.
        type Sums = (u32, u32, f32, Vec<String>, [u32; 2]);
        let mut skills: BTreeMap<String, Sums> = BTreeMap::new();
        for &k in &order {
            let (r, name) = &parts[k];
            if r.model != first.model
                || r.seed != first.seed
                || r.camera_noise != first.camera_noise
            {
                anyhow::bail!("{name}: another model or seed than {first_name}'s");
            }
            for (skill, v) in &r.skills {
                let e = skills
                    .entry(skill.clone())
                    .or_insert((0, 0, v.floor, Vec::new(), [0, 0]));
                e.0 += v.episodes;
                e.1 += v.successes;
                e.3.extend(v.failures.iter().cloned());
                e.4[0] += v.handover_episodes;
                e.4[1] += v.handover_successes;
            }
        }
        Ok(RegressReport {
            model: first.model.clone(),
            seed: first.seed,
            skills: skills
                .into_iter()
                .map(|(n, (eps, ok, floor, fails, [he, hs]))| {
                    (
                        n,
                        SkillVerdict::new(eps, ok, floor, fails).with_handovers(he, hs),
                    )
                })
                .collect(),
            shard: None,
            camera_noise: first.camera_noise.clone(),
        })
    }

    /// The verdict table, and the exit status: 0 when every skill passed, 1 otherwise.
    pub fn print(&self) -> ExitCode {
        let against = self.skills.values().find_map(|v| v.against.as_ref());
        println!(
            "{:<10} {:>8} {:>9} {:>6} {:>9} {:>6}{}  verdict",
            "skill",
            "episodes",
            "successes",
            "rate",
            "95% CI",
            "floor",
            if against.is_some() {
                "        old      p"
            } else {
                ""
            }
        );
        for (name, v) in &self.skills {
            let old = v.against.as_ref().map_or(String::new(), |a| {
                format!(
                    " {:>10} {:>6.3}",
                    format!("{}/{}", a.successes, a.episodes),
                    a.p
                )
            });
            let verdict = match &v.against {
                Some(a) if a.worse => "FAIL (worse than the old model)",
                _ if !v.passed => "FAIL",
                _ => "pass",
            };
            println!(
                "{name:<10} {:>8} {:>9} {:>5.0}% {:>9} {:>5.0}%{old}  {verdict}",
                v.episodes,
                v.successes,
                v.rate * 100.0,
                format!("{:.0}–{:.0}%", v.interval[0] * 100.0, v.interval[1] * 100.0),
                v.floor * 100.0,
            );
        }
        let replayed: Vec<String> = self
            .skills
            .iter()
            .filter(|(_, v)| v.handover_episodes > 0)
            .map(|(n, v)| format!("{n} {}/{}", v.handover_successes, v.handover_episodes))
            .collect();
        if !replayed.is_empty() {
            println!("of which from recorded hand-overs: {}", replayed.join(", "));
        }
        if let Some(a) = against {
            println!(
                "against {}: the same episodes; a skill fails when one-sided Fisher p < {FORGETTING_P}",
                a.model
            );
        }
        if self.skills.values().all(|v| v.passed) {
            ExitCode::SUCCESS
        } else {
            ExitCode::from(crate::exit::REGRESSION)
        }
    }
}

/// The episodes of a skill's suite: goals in turn, seeds derived from the run's seed.
fn suite(task: &Task, object: &crate::cell::ObjectKind, n: u32, seed: u64) -> Vec<PlannedEpisode> {
    (0..n as u64)
        .map(|i| {
            let goal = task.goals[i as usize % task.goals.len()];
            PlannedEpisode {
                seed: crate::eval::episode_seed(
                    seed,
                    object.name(),
                    goal,
                    i / task.goals.len() as u64,
                ),
                object: object.clone(),
                goal,
                scene: None,
                disturbance: None,
            }
        })
        .collect()
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let registry = args.plugins.load_all()?;
    crate::device::init_threads();
    let device = args.device.resolve()?;
    let engine = args.batch.inference.resolve(device)?;
    let model = LoadedModel::load(&args.model, device, engine)?;
    if model.kind != engine::PolicyKind::Must {
        anyhow::bail!(
            "{}: a {} model has no per-skill heads to regress",
            args.model.display(),
            model.kind.name()
        );
    }
    let skills: Vec<String> = if args.skills.is_empty() {
        model.heads.clone()
    } else {
        args.skills.clone()
    };
    let catalogue = Catalogue::builtin();
    let object = catalogue
        .get("long-box")
        .cloned()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let settings = LoopSettings::resolve(&model.file, &LoopOverrides::default());
    // Every skill's suite, in order: a shard runs its part of them all.
    let mut suites = Vec::new();
    for name in &skills {
        let plugin = registry
            .get(name)
            .ok_or_else(|| anyhow::anyhow!("--skill {name}: {}", registry.missing(name)))?;
        if model.head_index(name).is_none() {
            anyhow::bail!(
                "--skill {name}: {} has no head for it (expand it first)",
                args.model.display()
            );
        }
        let n = args
            .episodes
            .unwrap_or(plugin.descriptor.regression.episodes)
            .max(1);
        suites.push((name, plugin, n));
    }
    // The recorded hand-overs each suite replays after its sampled episodes.
    let mut recorded = Vec::new();
    for path in &args.starts {
        recorded.extend(crate::episode::handover::read(path)?);
    }
    // Per skill, its replays as planned episodes (made once, for every model of the run).
    let mut starts: BTreeMap<String, Vec<PlannedEpisode>> = BTreeMap::new();
    for suite in &mut suites {
        let name = suite.0;
        let mine: Vec<_> = recorded.iter().filter(|h| &h.skill == name).collect();
        if !args.starts.is_empty() && mine.is_empty() {
            eprintln!(
                "--starts: no recorded hand-over to `{name}`; its suite runs its sampler's episodes alone"
            );
        }
        let replays = mine
            .iter()
            .cycle()
            .take(suite.2 as usize)
            .enumerate()
            .map(|(i, h)| {
                let object = catalogue
                    .get(&h.object)
                    .cloned()
                    .map_err(|e| anyhow::anyhow!("--starts: a hand-over to `{name}`: {e}"))?;
                // Checked when the file was read.
                let scene = h.scene().map_err(|e| anyhow::anyhow!("--starts: {e}"))?;
                let seed = args.seed ^ 0x5EED_0A0E;
                Ok(PlannedEpisode {
                    seed: crate::eval::episode_seed(seed, &h.object, scene.goal, i as u64),
                    object,
                    goal: scene.goal,
                    scene: Some(scene),
                    disturbance: None,
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        suite.2 += replays.len() as u32;
        starts.insert(name.clone(), replays);
    }
    let shard = args.shard.unwrap_or(crate::shard::Shard::WHOLE);
    if !shard.is_whole() && args.out.is_none() {
        anyhow::bail!(
            "--shard needs --out: a shard's verdict is made by `must merge` over the parts' reports"
        );
    }
    if args.against.is_some() && !shard.is_whole() {
        anyhow::bail!("--against compares whole runs; it cannot be given with --shard");
    }
    if args.resume && args.out.is_none() {
        anyhow::bail!("--resume needs --out: the episode log it continues is kept there");
    }
    if let Some(out) = &args.out {
        crate::eval::log::refuse_earlier_run(out, args.resume)?;
    }
    let total: usize = suites.iter().map(|s| s.2 as usize).sum();
    let part = shard.range(total);
    // Each finished episode is logged as it finishes (with --out), for --resume; the old
    // model of --against has a log of its own.
    let open_log = |dir: &std::path::Path, file: &engine::ModelFile, name: &str| {
        let Some(out) = &args.out else {
            return Ok(None);
        };
        let run = serde_json::json!({
            "command": "regress",
            "model": dir.display().to_string(),
            "model_file": serde_json::to_value(file)?,
            "suites": suites.iter().map(|(n, _, k)| format!("{n}:{k}")).collect::<Vec<_>>(),
            "seed": args.seed,
            "batch": args.batch.size,
            "inference": engine.name(),
            "shard": shard.to_string(),
            "camera_noise": args.camera.camera_noise.to_string(),
        });
        EpisodeLog::open(
            &out.join(format!("episodes/{name}.jsonl")),
            run,
            args.resume,
        )
        .map(Some)
    };
    let run = Suites {
        suites: &suites,
        starts: &starts,
        part: part.clone(),
        registry: &registry,
        object: &object,
        seed: args.seed,
        camera: args.camera.camera_noise,
        batch: args.batch.size,
        settings: &settings,
    };
    let log = open_log(&args.model, &model.file, "regress")?;
    let (mut verdicts, mut faults) = run.run(&model, &args.model, log.as_ref())?;
    if let Some(old_dir) = &args.against {
        let old = LoadedModel::load(old_dir, device, engine)?;
        check_against(&model, &args.model, &old, old_dir, &suites)?;
        let log = open_log(old_dir, &old.file, "regress-against")?;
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
            .map(|(name, v)| {
                let v = match old_verdicts.get(&name) {
                    Some(o) => v.against(&label, o),
                    None => v,
                };
                (name, v)
            })
            .collect();
    }
    let report = RegressReport {
        model: args.model.display().to_string(),
        seed: args.seed,
        skills: verdicts,
        shard: (!shard.is_whole()).then_some(shard),
        camera_noise: (!args.camera.camera_noise.is_exact())
            .then(|| args.camera.camera_noise.to_string()),
    };
    let status = report.print();
    if let Some(out) = &args.out {
        create_dir(out)?;
        write_atomic(
            &out.join("report.json"),
            serde_json::to_string_pretty(&report)?.as_bytes(),
        )?;
        println!("wrote {}", out.join("report.json").display());
    }
    // A plugin fault says more than the floor: the skill's code failed, not its head.
    if faults > 0 {
        return Ok(super::eval::fault_status(faults));
    }
    if !shard.is_whole() {
        println!("shard {shard}: the verdict is `must merge`'s, over every shard's report");
        return Ok(ExitCode::SUCCESS);
    }
    Ok(status)
}

/// What every model of one `regress` run is checked on: the same suites, episodes and
/// closed-loop settings.
#[derive(Clone)]
struct Suites<'a> {
    /// Each skill, its plugin and its episodes: sampled, then `starts`' replays.
    suites: &'a [(&'a String, &'a crate::plugins::Plugin, u32)],
    starts: &'a BTreeMap<String, Vec<PlannedEpisode>>,
    part: std::ops::Range<usize>,
    registry: &'a crate::plugins::Registry,
    object: &'a crate::cell::ObjectKind,
    seed: u64,
    camera: crate::cell::CameraNoise,
    batch: usize,
    settings: &'a LoopSettings,
}

impl Suites<'_> {
    /// Run `model`'s heads through every suite's part of this run (the episodes `log`
    /// holds are kept): each skill's verdict, and the episodes lost to plugin faults.
    fn run(
        &self,
        model: &LoadedModel,
        dir: &std::path::Path,
        log: Option<&EpisodeLog>,
    ) -> anyhow::Result<(BTreeMap<String, SkillVerdict>, usize)> {
        let mut faults = 0;
        let mut verdicts = BTreeMap::new();
        let mut offset = 0usize;
        for &(name, plugin, n) in self.suites {
            // This suite's episodes within the shard's part of the run.
            let within = |i: usize| i.clamp(offset, offset + n as usize) - offset;
            let mine = within(self.part.start)..within(self.part.end);
            offset += n as usize;
            let floor = plugin.descriptor.regression;
            let task = Task::solo(plugin);
            let sequence = vec![plugin];
            let policy = bind(
                model,
                dir,
                &sequence,
                &self.registry.plugins,
                self.settings.clone(),
            )?;
            let replays = self.starts.get(name.as_str()).map_or(&[][..], |r| &r[..]);
            let sampled = n - replays.len() as u32;
            let mut planned = suite(&task, self.object, sampled, self.seed);
            planned.extend(replays.iter().cloned());
            let first = offset - n as usize;
            let mut entries: BTreeMap<usize, EpisodeEntry> = BTreeMap::new();
            let mut pending = Vec::new();
            for i in mine.clone() {
                match log.and_then(|l| l.done().get(&(first + i))) {
                    Some(l) => {
                        entries.insert(i, l.entry.clone());
                    }
                    None => pending.push(i),
                }
            }
            let bar = progress_bar(
                pending.len() as u64,
                &format!("regress {name} ({})", dir.display()),
            );
            let names = crate::eval::segment_names(&sequence);
            crate::eval::run_model_episodes(
                &sequence,
                &policy,
                &task,
                &planned,
                &pending,
                self.camera,
                0,
                self.batch,
                |i, o, _, _| {
                    let entry = EpisodeEntry::of(&o, Vec::new(), &names);
                    if let Some(log) = log {
                        log.append(&Logged {
                            index: first + i,
                            entry: entry.clone(),
                            frames: None,
                        })?;
                    }
                    entries.insert(i, entry);
                    bar.inc(1);
                    Ok(())
                },
            )?;
            bar.finish_and_clear();
            let episodes = entries.len();
            faults += entries.values().filter(|e| e.plugin_fault).count();
            let successes = entries.values().filter(|e| e.completed).count() as u32;
            let replayed = |i: &usize| *i >= sampled as usize;
            let failures = entries
                .iter()
                .filter(|(_, e)| !e.completed)
                .map(|(i, e)| {
                    format!(
                        "seed {}{}: {}",
                        e.seed,
                        if replayed(i) { " (hand-over)" } else { "" },
                        e.failure.as_deref().unwrap_or("did not finish")
                    )
                })
                .collect();
            let handover_episodes = entries.keys().filter(|i| replayed(i)).count() as u32;
            let handover_successes = entries
                .iter()
                .filter(|(i, e)| replayed(i) && e.completed)
                .count() as u32;
            verdicts.insert(
                name.clone(),
                SkillVerdict::new(episodes as u32, successes, floor.min_success, failures)
                    .with_handovers(handover_episodes, handover_successes),
            );
        }
        Ok((verdicts, faults))
    }
}

/// `--against`: the old model must be of the same backbone and have every checked skill.
fn check_against(
    model: &LoadedModel,
    dir: &std::path::Path,
    old: &LoadedModel,
    old_dir: &std::path::Path,
    suites: &[(&String, &crate::plugins::Plugin, u32)],
) -> anyhow::Result<()> {
    if old.kind != engine::PolicyKind::Must {
        anyhow::bail!(
            "--against {}: a {} model has no per-skill heads to compare",
            old_dir.display(),
            old.kind.name()
        );
    }
    let (file, old_file) = (&model.file, &old.file);
    if old_file.backbone_fingerprint != file.backbone_fingerprint || old.config != model.config {
        anyhow::bail!(
            "--against {}: another backbone than {}'s (fingerprint {} against {}); --against compares a model with the one it was expanded or fine-tuned from",
            old_dir.display(),
            dir.display(),
            old_file.backbone_fingerprint,
            file.backbone_fingerprint
        );
    }
    // A skill added since (by `expand`) has nothing to be compared with; a model that
    // shares no checked skill is not an earlier version of this one.
    let missing: Vec<&str> = suites
        .iter()
        .filter(|(name, _, _)| old.head_index(name).is_none())
        .map(|(name, _, _)| name.as_str())
        .collect();
    if missing.len() == suites.len() {
        anyhow::bail!(
            "--against {}: it has no head for {}",
            old_dir.display(),
            missing
                .iter()
                .map(|s| format!("`{s}`"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    for name in missing {
        eprintln!(
            "--against {}: no head for `{name}` (added since); it is held to its floor alone",
            old_dir.display()
        );
    }
    Ok(())
}
