//! The episode log: each finished episode of an `eval` or `regress` run, one JSON line,
//! written the moment it finishes, so that a run killed from outside loses only the
//! episodes in flight and `--resume` continues it.
//!
//! The first line names the run (its options, as JSON); a resumed run must be the same
//! run, or it is refused naming the first option that differs. A line cut short by the
//! kill is dropped on resume. Every episode is fixed by its seed, so the episodes a resumed
//! run adds are the ones the uninterrupted run would have had, and the report built from
//! the log is the same.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::Context as _;
use serde::{Deserialize, Serialize};

use super::EpisodeEntry;

/// One finished episode.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Logged {
    /// The episode's number in the run.
    pub index: usize,
    pub entry: EpisodeEntry,
    /// Frames of its animation, when one was drawn.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames: Option<usize>,
}

#[derive(Serialize, Deserialize)]
struct Header {
    must_episode_log: u32,
    run: serde_json::Value,
}

/// A run's episode log, open for appending.
pub struct EpisodeLog {
    path: PathBuf,
    file: Mutex<std::fs::File>,
    done: BTreeMap<usize, Logged>,
}

impl EpisodeLog {
    /// Open the log at `path` for the run described by `run`. With `resume`, the episodes
    /// of an earlier log of this same run are kept; otherwise any earlier log is replaced.
    pub fn open(path: &Path, run: serde_json::Value, resume: bool) -> anyhow::Result<EpisodeLog> {
        if let Some(dir) = path.parent() {
            crate::fsutil::create_dir(dir)?;
        }
        let mut done = BTreeMap::new();
        if resume && path.exists() {
            done = read_same_run(path, &run)?;
        }
        // Rewrite the log whole (header and the kept lines) before appending to it.
        let mut text = serde_json::to_string(&Header {
            must_episode_log: 1,
            run,
        })?;
        text.push('\n');
        for l in done.values() {
            text.push_str(&serde_json::to_string(l)?);
            text.push('\n');
        }
        crate::fsutil::write_atomic(path, text.as_bytes())?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("episode log {}", path.display()))?;
        Ok(EpisodeLog {
            path: path.to_path_buf(),
            file: Mutex::new(file),
            done,
        })
    }

    /// The episodes an earlier run of this one finished.
    pub fn done(&self) -> &BTreeMap<usize, Logged> {
        &self.done
    }

    /// Record a finished episode: one line, written whole, in one call.
    pub fn append(&self, logged: &Logged) -> anyhow::Result<()> {
        let mut line = serde_json::to_string(logged)?;
        line.push('\n');
        let mut f = self.file.lock().unwrap_or_else(|e| e.into_inner());
        f.write_all(line.as_bytes())
            .with_context(|| format!("episode log {}", self.path.display()))
    }
}

/// The episodes of the log at `path`, refusing a log of another run.
fn read_same_run(path: &Path, run: &serde_json::Value) -> anyhow::Result<BTreeMap<usize, Logged>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("episode log {}", path.display()))?;
    let mut lines = text.lines();
    let header: Header = lines
        .next()
        .and_then(|l| serde_json::from_str(l).ok())
        .ok_or_else(|| anyhow::anyhow!("{}: not an episode log", path.display()))?;
    // Compared as the log holds it, text read back: a float parsed from its text need not
    // be the float it was written from, to the last bit.
    let run: serde_json::Value = serde_json::from_str(&run.to_string())?;
    let run = &run;
    if header.run != *run {
        let differs = first_difference(&header.run, run);
        anyhow::bail!(
            "--resume: {} is of another run ({differs} differs); give the same options, or \
             drop --resume to start again",
            path.display()
        );
    }
    Ok(read_entries(lines))
}

/// Every whole line's episode; the last line may have been cut short by a kill.
fn read_entries<'a>(lines: impl Iterator<Item = &'a str>) -> BTreeMap<usize, Logged> {
    lines
        .filter_map(|l| serde_json::from_str::<Logged>(l).ok())
        .map(|l| (l.index, l))
        .collect()
}

/// The episodes in the log at `path`, whatever run it is (for a report written as the run
/// stops).
/// Refuse an output folder that holds an earlier run (a report or an episode log) unless
/// the run continues it: writing over it would lose that run without a word, as `train`,
/// `collect` and `expand` never do.
pub fn refuse_earlier_run(out: &Path, resume: bool) -> anyhow::Result<()> {
    if resume {
        return Ok(());
    }
    for earlier in ["report.json", "episodes"] {
        if out.join(earlier).exists() {
            anyhow::bail!(
                "{} holds an earlier run ({earlier}); choose another --out, remove it, or add \
                 --resume to continue that run",
                out.display()
            );
        }
    }
    Ok(())
}

pub fn read_log(path: &Path) -> anyhow::Result<Vec<Logged>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("episode log {}", path.display()))?;
    Ok(read_entries(text.lines().skip(1)).into_values().collect())
}

fn first_difference(a: &serde_json::Value, b: &serde_json::Value) -> String {
    match (a, b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            for (k, v) in x {
                if y.get(k) != Some(v) {
                    return k.clone();
                }
            }
            y.keys()
                .find(|k| !x.contains_key(*k))
                .cloned()
                .unwrap_or_else(|| "the run".into())
        }
        _ => "the run".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(seed: u64) -> EpisodeEntry {
        EpisodeEntry {
            seed,
            object: "long-box".into(),
            goal: "top-left".into(),
            completed: seed.is_multiple_of(2),
            execution_steps: Some(300),
            total_steps: 400,
            skills_completed: vec!["pick".into()],
            skills_own_test: vec![],
            segments_completed: vec![],
            failure: None,
            plugin_fault: false,
            final_object: None,
            inferences: vec![],
            handovers: vec![],
            disturbance: None,
            start: None,
            rewinds: 0,
        }
    }

    #[test]
    fn a_resumed_log_keeps_whole_lines_and_refuses_another_run() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("episodes/expert.jsonl");
        let run = serde_json::json!({"seed": 1, "task": "t"});
        let log = EpisodeLog::open(&path, run.clone(), false).unwrap();
        for i in [2, 0] {
            log.append(&Logged {
                index: i,
                entry: entry(i as u64),
                frames: None,
            })
            .unwrap();
        }
        drop(log);
        // A kill mid-line.
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        f.write_all(b"{\"index\":1,\"entr").unwrap();
        let log = EpisodeLog::open(&path, run.clone(), true).unwrap();
        assert_eq!(log.done().keys().copied().collect::<Vec<_>>(), vec![0, 2]);
        assert_eq!(log.done()[&2].entry, entry(2));
        let other = serde_json::json!({"seed": 2, "task": "t"});
        let err = EpisodeLog::open(&path, other, true)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("seed differs"), "{err}");
        // Without --resume the log starts again.
        let log = EpisodeLog::open(&path, run, false).unwrap();
        assert!(log.done().is_empty());
    }
}
