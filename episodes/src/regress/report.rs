//! What `regress` finds: a verdict per skill (against its floor, and against an earlier
//! model), and the report that holds them.

use std::collections::BTreeMap;
use std::process::ExitCode;

use serde::{Deserialize, Serialize};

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
    pub(super) fn new(
        episodes: u32,
        successes: u32,
        floor: f32,
        failures: Vec<String>,
    ) -> SkillVerdict {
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
    pub(super) fn with_handovers(mut self, episodes: u32, successes: u32) -> SkillVerdict {
        self.handover_episodes = episodes;
        self.handover_successes = successes;
        self
    }

    /// Compare with the old model's run of the same episodes: fail when significantly worse.
    pub(super) fn against(mut self, model: &str, old: &SkillVerdict) -> SkillVerdict {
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
    /// The whole run's report from the folders of its shards, written to `out`.
    pub fn merge_folders(
        shards: &[std::path::PathBuf],
        out: &std::path::Path,
    ) -> anyhow::Result<Self> {
        let parts = shards
            .iter()
            .map(|d| {
                Ok((
                    crate::shard::parse_report::<Self>(d)?,
                    d.display().to_string(),
                ))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let whole = Self::merge(&parts)?;
        crate::fsutil::create_dir(out)?;
        crate::fsutil::write_atomic(
            &out.join("report.json"),
            serde_json::to_string_pretty(&whole)?.as_bytes(),
        )?;
        Ok(whole)
    }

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
