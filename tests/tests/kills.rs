//! Killed at any moment (SIGKILL, no chance to clean up), a command leaves either no output
//! or the whole of it, never part: `collect`'s and `merge`'s dataset, `expand`'s and
//! `finetune`'s model, `eval`'s report. Each command is killed after a spread of delays,
//! from before it has read its input to after it has written its output, and what is on
//! disk is checked each time.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use must::dataset::Dataset;
use must_tests::{must_bin, repo_root};

/// Delays after the start at which each command is killed (milliseconds): the last ones
/// fall after a short run has finished on a fast machine, where the whole output must be
/// there.
const DELAYS_MS: [u64; 8] = [0, 20, 60, 150, 300, 600, 1200, 2500];

fn must_cmd(args: &[String]) -> Command {
    let mut cmd = Command::new(must_bin());
    cmd.args(args).current_dir(repo_root());
    cmd
}

/// Run `must args` into `<dir>/<what>-<i>` for every delay, killed after it, and check that
/// the output (`output(folder)`: the folder, or a file in it) is absent or passes `whole`.
/// Then run it to its end once: its output must be there and pass `whole`, so that the
/// check the killed runs pass is one a real output passes, not one nothing can.
fn killed_runs_leave_none_or_whole(
    dir: &Path,
    what: &str,
    args: impl Fn(&Path) -> Vec<String>,
    output: impl Fn(&Path) -> PathBuf,
    whole: impl Fn(&Path) -> Result<(), String>,
) {
    for (i, ms) in DELAYS_MS.iter().enumerate() {
        let folder = dir.join(format!("{what}-{i}"));
        let mut child = must_cmd(&args(&folder))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start must");
        std::thread::sleep(Duration::from_millis(*ms));
        let _ = child.kill();
        let _ = child.wait();
        let out = output(&folder);
        if out.exists()
            && let Err(e) = whole(&out)
        {
            panic!(
                "{what}: a run killed after {ms} ms left part of {}: {e}",
                out.display()
            );
        }
    }
    let folder = dir.join(format!("{what}-finished"));
    let o = must_cmd(&args(&folder)).output().expect("run must");
    assert!(
        o.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    whole(&output(&folder))
        .unwrap_or_else(|e| panic!("{what}: the finished run's output fails the check: {e}"));
}

/// `fixed` followed by `--out out`.
fn with_out(fixed: &[&str], out: &Path) -> Vec<String> {
    fixed
        .iter()
        .map(|s| s.to_string())
        .chain(["--out".to_string(), out.to_str().unwrap().to_string()])
        .collect()
}

/// The folder itself is the output.
fn itself(folder: &Path) -> PathBuf {
    folder.to_path_buf()
}

/// A dataset of `episodes` episodes (any number if `None`) that opens and decodes whole.
fn whole_dataset(dir: &Path, episodes: Option<usize>) -> Result<(), String> {
    let ds = Dataset::open(dir).map_err(|e| format!("{e:#}"))?;
    let n = ds.manifest.episodes.len();
    if episodes.is_some_and(|want| want != n) {
        return Err(format!("{n} episodes"));
    }
    for e in 0..n {
        ds.episode(e).map_err(|e| format!("{e:#}"))?;
    }
    Ok(())
}

fn whole_model(dir: &Path) -> Result<(), String> {
    backbone::load(dir, tch::Device::Cpu)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

#[test]
fn a_killed_collect_leaves_no_dataset_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    killed_runs_leave_none_or_whole(
        d.path(),
        "collect",
        |out| {
            with_out(
                &[
                    "collect",
                    "--task",
                    "tasks/pick-n-pack.toml",
                    "--episodes",
                    "6",
                ],
                out,
            )
        },
        itself,
        |dir| whole_dataset(dir, None),
    );
}

#[test]
fn a_killed_expand_leaves_no_model_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    killed_runs_leave_none_or_whole(
        d.path(),
        "expand",
        |out| {
            with_out(
                &[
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
                ],
                out,
            )
        },
        itself,
        whole_model,
    );
}

#[test]
fn a_killed_finetune_leaves_no_model_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    killed_runs_leave_none_or_whole(
        d.path(),
        "finetune",
        |out| {
            with_out(
                &[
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
                ],
                out,
            )
        },
        itself,
        whole_model,
    );
}

#[test]
fn a_killed_eval_leaves_no_report_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    killed_runs_leave_none_or_whole(
        d.path(),
        "eval",
        |out| {
            with_out(
                &[
                    "eval",
                    "--task",
                    "tasks/pick-n-pack.toml",
                    "--policy",
                    "model",
                    "--model",
                    "models/default",
                    "--episodes-per-goal",
                    "1",
                ],
                out,
            )
        },
        |folder| folder.join("report.json"),
        |report| {
            let text = std::fs::read_to_string(report).map_err(|e| e.to_string())?;
            let r: serde_json::Value = serde_json::from_str(&text).map_err(|e| e.to_string())?;
            let n = r["episode_results"].as_array().map_or(0, Vec::len);
            if n == 4 {
                Ok(())
            } else {
                Err(format!("{n} episodes in the report"))
            }
        },
    );
}

#[test]
fn a_killed_merge_leaves_no_dataset_or_a_whole_one() {
    let d = tempfile::tempdir().unwrap();
    let shards: Vec<String> = (0..2)
        .map(|i| {
            let out = d.path().join(format!("shard-{i}"));
            let shard = format!("{i}/2");
            let args = with_out(
                &[
                    "collect",
                    "--task",
                    "tasks/pick-n-pack.toml",
                    "--episodes",
                    "6",
                    "--shard",
                    &shard,
                ],
                &out,
            );
            let o = must_cmd(&args).output().unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            out.to_str().unwrap().to_string()
        })
        .collect();
    killed_runs_leave_none_or_whole(
        d.path(),
        "merge",
        |out| {
            let mut args = with_out(&["merge"], out);
            args.extend(shards.iter().cloned());
            args
        },
        itself,
        |dir| whole_dataset(dir, Some(6)),
    );
}
