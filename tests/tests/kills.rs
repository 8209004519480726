//! Killed at any moment (SIGKILL, no chance to clean up), a command leaves either no output
//! or the whole of it, never part: `collect`'s dataset, `expand`'s model, `eval`'s report.
//! Each command is killed after a spread of delays, from before it has read its input to
//! after it has written its output, and what is on disk is checked each time.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use must::dataset::Dataset;
use must_tests::{must_bin, repo_root};

/// Delays after the start at which each command is killed (milliseconds): the last ones
/// fall after a short run has finished on a fast machine, where the whole output must be
/// there.
const DELAYS_MS: [u64; 8] = [0, 20, 60, 150, 300, 600, 1200, 2500];

/// Run `must args`, kill it after `delay` (if it is still running), and wait for it.
fn run_killed(args: &[&str], delay: Duration) {
    let mut child = Command::new(must_bin())
        .args(args)
        .current_dir(repo_root())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start must");
    std::thread::sleep(delay);
    let _ = child.kill();
    let _ = child.wait();
}

/// The output `out` is absent, or `whole` accepts it.
fn none_or_whole(out: &Path, what: &str, whole: impl Fn(&Path) -> Result<(), String>) {
    if out.exists() {
        if let Err(e) = whole(out) {
            panic!("{what}: a killed run left part of {}: {e}", out.display());
        }
    }
}

/// Run `must args` to its end: its output must be there and whole (so that the check a
/// killed run's output passes is one a real output passes, not one nothing can).
fn finished_is_whole(
    args: &[&str],
    out: &Path,
    what: &str,
    whole: impl Fn(&Path) -> Result<(), String>,
) {
    let o = Command::new(must_bin())
        .args(args)
        .current_dir(repo_root())
        .output()
        .expect("run must");
    assert!(
        o.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    whole(out).unwrap_or_else(|e| panic!("{what}: the finished run's output fails the check: {e}"));
}

#[test]
fn a_killed_collect_leaves_no_dataset_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    let whole = |dir: &Path| -> Result<(), String> {
        let ds = Dataset::open(dir).map_err(|e| format!("{e:#}"))?;
        for e in 0..ds.manifest.episodes.len() {
            ds.episode(e).map_err(|e| format!("{e:#}"))?;
        }
        Ok(())
    };
    let args = |out: &Path| -> Vec<String> {
        [
            "collect",
            "--task",
            "tasks/pick-n-pack.toml",
            "--episodes",
            "6",
            "--out",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([out.to_str().unwrap().to_string()])
        .collect()
    };
    for (i, ms) in DELAYS_MS.iter().enumerate() {
        let out = d.path().join(format!("ds-{i}"));
        let a = args(&out);
        run_killed(
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
            Duration::from_millis(*ms),
        );
        none_or_whole(&out, "collect", whole);
    }
    let out = d.path().join("ds-finished");
    let a = args(&out);
    finished_is_whole(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        &out,
        "collect",
        whole,
    );
}

#[test]
fn a_killed_expand_leaves_no_model_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    let whole = |dir: &Path| -> Result<(), String> {
        backbone::load(dir, tch::Device::Cpu)
            .map(|_| ())
            .map_err(|e| e.to_string())
    };
    let args = |out: &Path| -> Vec<String> {
        [
            "expand",
            "--model",
            "models/base",
            "--skill",
            "center",
            "--task",
            "tasks/center-n-pack.toml",
            "--episodes",
            "4",
            "--steps",
            "40",
            "--out",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([out.to_str().unwrap().to_string()])
        .collect()
    };
    for (i, ms) in DELAYS_MS.iter().enumerate() {
        let out = d.path().join(format!("model-{i}"));
        let a = args(&out);
        run_killed(
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
            Duration::from_millis(*ms),
        );
        none_or_whole(&out, "expand", whole);
    }
    let out = d.path().join("model-finished");
    let a = args(&out);
    finished_is_whole(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        &out,
        "expand",
        whole,
    );
}

#[test]
fn a_killed_eval_leaves_no_report_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    let whole = |report: &Path| -> Result<(), String> {
        let text = std::fs::read_to_string(report).map_err(|e| e.to_string())?;
        let r: serde_json::Value = serde_json::from_str(&text).map_err(|e| e.to_string())?;
        let n = r["episode_results"].as_array().map_or(0, Vec::len);
        if n == 4 {
            Ok(())
        } else {
            Err(format!("{n} episodes in the report"))
        }
    };
    let args = |out: &Path| -> Vec<String> {
        [
            "eval",
            "--task",
            "tasks/pick-n-pack.toml",
            "--policy",
            "model",
            "--model",
            "models/default",
            "--episodes-per-goal",
            "1",
            "--out",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([out.to_str().unwrap().to_string()])
        .collect()
    };
    for (i, ms) in DELAYS_MS.iter().enumerate() {
        let out = d.path().join(format!("eval-{i}"));
        let a = args(&out);
        run_killed(
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
            Duration::from_millis(*ms),
        );
        none_or_whole(&out.join("report.json"), "eval", whole);
    }
    let out = d.path().join("eval-finished");
    let a = args(&out);
    finished_is_whole(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        &out.join("report.json"),
        "eval",
        whole,
    );
}

#[test]
fn a_killed_finetune_leaves_no_model_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    let whole = |dir: &Path| -> Result<(), String> {
        backbone::load(dir, tch::Device::Cpu)
            .map(|_| ())
            .map_err(|e| e.to_string())
    };
    let args = |out: &Path| -> Vec<String> {
        [
            "finetune",
            "--model",
            "models/default",
            "--skill",
            "center",
            "--task",
            "tasks/center-n-pack.toml",
            "--with-progress",
            "--episodes",
            "4",
            "--steps",
            "40",
            "--out",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([out.to_str().unwrap().to_string()])
        .collect()
    };
    for (i, ms) in DELAYS_MS.iter().enumerate() {
        let out = d.path().join(format!("model-{i}"));
        let a = args(&out);
        run_killed(
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
            Duration::from_millis(*ms),
        );
        none_or_whole(&out, "finetune", whole);
    }
    let out = d.path().join("model-finished");
    let a = args(&out);
    finished_is_whole(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        &out,
        "finetune",
        whole,
    );
}

#[test]
fn a_killed_merge_leaves_no_dataset_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    let shards: Vec<String> = (0..2)
        .map(|i| {
            let out = d.path().join(format!("shard-{i}"));
            let shard = format!("{i}/2");
            let o = Command::new(must_bin())
                .args([
                    "collect",
                    "--task",
                    "tasks/pick-n-pack.toml",
                    "--episodes",
                    "6",
                    "--shard",
                    &shard,
                    "--out",
                    out.to_str().unwrap(),
                ])
                .current_dir(repo_root())
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            out.to_str().unwrap().to_string()
        })
        .collect();
    let whole = |dir: &Path| -> Result<(), String> {
        let ds = Dataset::open(dir).map_err(|e| format!("{e:#}"))?;
        if ds.manifest.episodes.len() != 6 {
            return Err(format!("{} episodes", ds.manifest.episodes.len()));
        }
        for e in 0..ds.manifest.episodes.len() {
            ds.episode(e).map_err(|e| format!("{e:#}"))?;
        }
        Ok(())
    };
    let args = |out: &Path| -> Vec<String> {
        [
            "merge".to_string(),
            "--out".into(),
            out.to_str().unwrap().into(),
        ]
        .into_iter()
        .chain(shards.iter().cloned())
        .collect()
    };
    for (i, ms) in DELAYS_MS.iter().enumerate() {
        let out = d.path().join(format!("merged-{i}"));
        let a = args(&out);
        run_killed(
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
            Duration::from_millis(*ms),
        );
        none_or_whole(&out, "merge", whole);
    }
    let out = d.path().join("merged-finished");
    let a = args(&out);
    finished_is_whole(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        &out,
        "merge",
        whole,
    );
}
