//! Plugins that crash, abort, exit, hang or exhaust memory fail their own episodes only;
//! an in-process hang stops the run with what it finished; a stopped run resumes to the
//! report an uninterrupted one writes.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use must_tests::{copy_lib, must_bin, must_with_env, stderr};

/// A folder with the faulty fixture as `libfaulty.so` and a task over it: goals top-left
/// (episodes that complete) and top-right (where the fixture fails from step 30).
fn setup() -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let plugins = d.path().join("plugins");
    std::fs::create_dir(&plugins).unwrap();
    copy_lib("fixture_faulty", &plugins, "libfaulty.so");
    let task = d.path().join("faulty.toml");
    std::fs::write(
        &task,
        "name='f'\nsequence=['faulty']\ngoals=['top-left','top-right']\nobjects=['long-box']\nstep_limit=80\nhold_steps=1\n",
    )
    .unwrap();
    (d, task)
}

fn eval_args<'a>(d: &'a Path, task: &'a Path, out: &'a Path, extra: &[&'a str]) -> Vec<String> {
    let mut args: Vec<String> = [
        "eval",
        "--task",
        task.to_str().unwrap(),
        "--episodes-per-goal",
        "2",
        "--plugins",
        d.join("plugins").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn run(d: &Path, task: &Path, out: &Path, extra: &[&str], mode: &str) -> std::process::Output {
    let args = eval_args(d, task, out, extra);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    must_with_env(&args, &[("MUST_FAULTY_MODE", mode)])
}

fn report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

/// Each episode's result, without what differs between runs of one report (nothing yet).
fn episodes(r: &serde_json::Value) -> Vec<serde_json::Value> {
    r["episode_results"].as_array().unwrap().clone()
}

/// Every episode gets a child no earlier episode used: a plugin that keeps state in its
/// statics (here: one that aborts when reset a second time in one process) gives each
/// episode the same start, and a leak or an allocation of one episode never spends the
/// memory limit of the next.
#[test]
fn each_isolated_episode_runs_in_a_child_of_its_own() {
    let (d, task) = setup();
    let out = d.path().join("eval-statics");
    let mut args = eval_args(d.path(), &task, &out, &[]);
    let per_goal = args
        .iter()
        .position(|a| a == "--episodes-per-goal")
        .unwrap()
        + 1;
    args[per_goal] = "4".into();
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = must_with_env(&args, &[("MUST_FAULTY_MODE", "statics")]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let r = report(&out);
    assert_eq!(r["episodes"], 8);
    assert_eq!(
        r["plugin_faults"].as_u64().unwrap_or(0),
        0,
        "written only when some"
    );
    assert!(episodes(&r).iter().all(|e| e["completed"] == true));
}

#[test]
fn a_crashing_plugin_fails_its_own_episodes_and_the_run_finishes() {
    for (mode, how) in [
        ("segfault", "killed by signal 11 (SIGSEGV)"),
        ("abort", "killed by signal 6 (SIGABRT)"),
        ("exit", "exited with status 7"),
        // Under the child's memory limit the allocation fails there, and it aborts.
        ("oom", "killed by signal 6 (SIGABRT)"),
    ] {
        let (d, task) = setup();
        let out = d.path().join(format!("eval-{mode}"));
        // Plugins from --plugins folders are isolated by default.
        let o = run(d.path(), &task, &out, &["--plugin-memory", "256"], mode);
        assert_eq!(o.status.code(), Some(3), "{mode}: {}", stderr(&o));
        let r = report(&out);
        assert_eq!(r["episodes"], 4);
        assert_eq!(r["plugin_faults"], 2, "{mode}");
        for e in episodes(&r) {
            if e["goal"] == "top-left" {
                assert_eq!(e["completed"], true, "{mode}: {e}");
            } else {
                let why = e["failure"].as_str().unwrap();
                assert!(
                    why.contains("libfaulty.so") && why.contains("in act") && why.contains(how),
                    "{mode}: {why}"
                );
                assert_eq!(e["plugin_fault"], true);
            }
        }
        if mode == "oom" {
            assert!(
                stderr(&o).contains("memory allocation"),
                "the child's own message is forwarded: {}",
                stderr(&o)
            );
        }
    }
}

#[test]
fn an_isolated_call_past_the_time_out_fails_its_episode() {
    let (d, task) = setup();
    let out = d.path().join("eval");
    let o = run(d.path(), &task, &out, &["--plugin-timeout", "1"], "hang");
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let r = report(&out);
    let failed: Vec<String> = episodes(&r)
        .iter()
        .filter_map(|e| e["failure"].as_str().map(String::from))
        .collect();
    assert_eq!(failed.len(), 2);
    assert!(
        failed
            .iter()
            .all(|f| f.contains("libfaulty.so") && f.contains("act") && f.contains("within 1 s")),
        "{failed:?}"
    );
}

/// With `--isolate all` an episode's skills share one child: a crash or a hang of the
/// fixture while the host waits on `push`'s reply in that child is still named as the
/// fixture's, in the call it was in.
#[test]
fn a_fault_in_a_shared_child_names_the_plugin_that_was_in_a_call() {
    for (mode, how, extra) in [
        ("segfault", "killed by signal 11 (SIGSEGV)", "5"),
        ("hang", "within 1 s", "1"),
    ] {
        let (d, _) = setup();
        let task = d.path().join("shared.toml");
        std::fs::write(
            &task,
            "name='s'\nsequence=['faulty','push']\ngoals=['top-left','top-right']\nobjects=['long-box']\nstep_limit=80\nhold_steps=1\n",
        )
        .unwrap();
        let out = d.path().join(format!("eval-{mode}"));
        let o = run(
            d.path(),
            &task,
            &out,
            &["--isolate", "all", "--plugin-timeout", extra],
            mode,
        );
        assert_eq!(o.status.code(), Some(3), "{mode}: {}", stderr(&o));
        let r = report(&out);
        assert_eq!(r["episodes"], 4);
        assert_eq!(r["plugin_faults"], 2, "{mode}");
        for e in episodes(&r) {
            if e["goal"] == "top-right" {
                let why = e["failure"].as_str().unwrap();
                assert!(
                    why.contains("libfaulty.so") && why.contains("in act") && why.contains(how),
                    "{mode}: {why}"
                );
                assert!(why.contains("share"), "{mode}: {why}");
            } else {
                assert_ne!(e["plugin_fault"], true, "{mode}: {e}");
            }
        }
    }
}

#[test]
fn isolated_and_in_process_plugins_give_the_same_report() {
    let (d, task) = setup();
    let a = d.path().join("isolated");
    let b = d.path().join("in-process");
    assert!(
        run(d.path(), &task, &a, &["--isolate"], "none")
            .status
            .success()
    );
    assert!(
        run(d.path(), &task, &b, &["--isolate", "none"], "none")
            .status
            .success()
    );
    assert_eq!(episodes(&report(&a)), episodes(&report(&b)));
    assert_eq!(report(&a)["task_completion"], 1.0);
}

#[test]
fn an_in_process_hang_stops_the_run_with_its_report_and_resume_completes_it() {
    let (d, task) = setup();
    let whole = d.path().join("whole");
    assert!(
        run(d.path(), &task, &whole, &["--isolate", "none"], "none")
            .status
            .success()
    );

    let out = d.path().join("stopped");
    let o = run(
        d.path(),
        &task,
        &out,
        &["--isolate", "none", "--plugin-timeout", "1"],
        "hang",
    );
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("libfaulty.so") && err.contains("did not return from act within 1 s"),
        "{err}"
    );
    let stopped = report(&out);
    assert!(stopped["stopped"].as_str().unwrap().contains("act"));
    assert!(stopped["episodes"].as_u64().unwrap() < 4);

    // The plugin mended, the run continues where it stopped.
    let o = run(
        d.path(),
        &task,
        &out,
        &["--isolate", "none", "--resume"],
        "none",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(episodes(&report(&out)), episodes(&report(&whole)));
    assert!(report(&out).get("stopped").is_none());
}

#[test]
fn a_killed_eval_resumes_to_the_uninterrupted_report() {
    let (d, task) = setup();
    let whole = d.path().join("whole");
    assert!(run(d.path(), &task, &whole, &[], "none").status.success());

    // The top-right episodes hang (isolated, with a long time-out) once the two top-left
    // ones have finished; the run is then killed from outside.
    let out = d.path().join("killed");
    let args = eval_args(d.path(), &task, &out, &["--plugin-timeout", "120"]);
    let mut child = Command::new(must_bin())
        .args(&args)
        .env("MUST_FAULTY_MODE", "hang")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let log = out.join("episodes/expert.jsonl");
    let start = Instant::now();
    loop {
        let lines = std::fs::read_to_string(&log).map_or(0, |t| t.lines().count());
        if lines >= 3 {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no episodes logged"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!out.join("report.json").exists());

    let o = run(d.path(), &task, &out, &["--resume"], "none");
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(episodes(&report(&out)), episodes(&report(&whole)));

    // Another run's options are refused by name.
    let o = run(d.path(), &task, &out, &["--resume", "--seed", "7"], "none");
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("seed differs"), "{}", stderr(&o));
}
