//! Killed at any moment (SIGKILL, no chance to clean up), a command leaves either no output
//! or the whole of it, never part: `collect`'s and `merge`'s dataset, `expand`'s and
//! `finetune`'s model, `eval`'s report; a killed `train` resumed gives the uninterrupted
//! run's model bit for bit. Each command is run to its end once, timed, and then killed at
//! random moments spread over that time and a little past it, and what is on disk is
//! checked each time. The moments are drawn from a seed printed by each test
//! (`MUST_KILL_SEED` replays one; `MUST_KILL_RUNS` sets how many kills, 8 by default).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use must::dataset::Dataset;
use must_tests::{must_bin, repo_root};

fn must_cmd(args: &[String]) -> Command {
    let mut cmd = Command::new(must_bin());
    cmd.args(args).current_dir(repo_root());
    cmd
}

/// Moments at which to kill a run that takes `whole` to finish: uniform over 0 to 1.2 ×
/// `whole` (the last ones fall after the run has finished, where its whole output must be
/// there), from a seed that a failure names.
struct KillMoments {
    seed: u64,
    state: u64,
}

impl KillMoments {
    fn new(what: &str) -> KillMoments {
        let seed = std::env::var("MUST_KILL_SEED")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| {
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64)
            });
        eprintln!("{what}: kill moments from MUST_KILL_SEED={seed}");
        KillMoments { seed, state: seed }
    }

    fn runs() -> usize {
        std::env::var("MUST_KILL_RUNS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(8)
    }

    /// The next moment (splitmix64).
    fn next(&mut self, whole: Duration) -> Duration {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        whole.mul_f64(1.2 * (z >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// Run `must args` into `folder`, killed (SIGKILL) after `after`.
fn kill_after(args: &[String], after: Duration) {
    let mut child = must_cmd(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start must");
    std::thread::sleep(after);
    let _ = child.kill();
    let _ = child.wait();
}

/// Run `must args` to its end; how long it took.
fn finished(what: &str, args: &[String]) -> Duration {
    let start = Instant::now();
    let o = must_cmd(args).output().expect("run must");
    assert!(
        o.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    start.elapsed()
}

/// Run `must args` into `<dir>/<what>-finished` to its end, and check its output
/// (`output(folder)`: the folder, or a file in it) passes `whole`, so that the check the
/// killed runs pass is one a real output passes, not one nothing can. Then run it into
/// `<dir>/<what>-<i>`, killed at random moments, and check that each output is absent or
/// passes `whole`.
fn killed_runs_leave_none_or_whole(
    dir: &Path,
    what: &str,
    args: impl Fn(&Path) -> Vec<String>,
    output: impl Fn(&Path) -> PathBuf,
    whole: impl Fn(&Path) -> Result<(), String>,
) {
    let folder = dir.join(format!("{what}-finished"));
    let took = finished(what, &args(&folder));
    whole(&output(&folder))
        .unwrap_or_else(|e| panic!("{what}: the finished run's output fails the check: {e}"));
    let mut moments = KillMoments::new(what);
    for i in 0..KillMoments::runs() {
        let folder = dir.join(format!("{what}-{i}"));
        let after = moments.next(took);
        kill_after(&args(&folder), after);
        let out = output(&folder);
        if out.exists()
            && let Err(e) = whole(&out)
        {
            panic!(
                "{what}: a run killed after {} ms (MUST_KILL_SEED={}) left part of {}: {e}",
                after.as_millis(),
                moments.seed,
                out.display()
            );
        }
    }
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

/// The bytes of every file under `dir` but its `model.toml` (whose training record names
/// the run's folder).
fn weight_bytes(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    must_tests::files_under(dir, |p| p.file_name().is_some_and(|n| n != "model.toml"))
}

#[test]
fn a_killed_train_resumed_is_the_uninterrupted_run_bit_for_bit() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    let o = must_cmd(&with_out(
        &[
            "collect",
            "--task",
            "tasks/pick-n-pack.toml",
            "--episodes",
            "2",
        ],
        &data,
    ))
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let args = |out: &Path, resume: bool| {
        let mut a = with_out(
            &[
                "train",
                "--data",
                data.to_str().unwrap(),
                "--steps",
                "60",
                "--batch-size",
                "8",
                "--checkpoint-every",
                "7",
            ],
            out,
        );
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let uninterrupted = d.path().join("whole");
    let took = finished("train", &args(&uninterrupted, false));
    let want = weight_bytes(&uninterrupted);
    assert!(
        want.iter().any(|(p, _)| p.ends_with("loss.csv")),
        "{want:?}"
    );
    let mut moments = KillMoments::new("train");
    for i in 0..KillMoments::runs() {
        let out = d.path().join(format!("train-{i}"));
        let after = moments.next(took);
        kill_after(&args(&out, false), after);
        if !out.join("model.toml").exists() {
            finished("train --resume", &args(&out, true));
        }
        assert!(
            weight_bytes(&out) == want,
            "train killed after {} ms (MUST_KILL_SEED={}) and resumed differs from the \
             uninterrupted run",
            after.as_millis(),
            moments.seed
        );
    }
}
