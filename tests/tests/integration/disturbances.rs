//! `eval --disturb` and `collect --disturb`: the world undoes or pre-empts a skill, the
//! report says what was done and when, and the experts take the task up again.

use must_tests::*;

fn report(out: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

/// Pick-n-pack, `per_goal` episodes a goal, disturbed by `kind`: the experts, unless
/// `extra` names another policy.
fn disturbed_eval(
    kind: &str,
    per_goal: &str,
    out: &std::path::Path,
    extra: &[&str],
) -> serde_json::Value {
    let args = [
        &[
            "eval",
            "--task",
            "tasks/pick-n-pack.toml",
            "--episodes-per-goal",
            per_goal,
            "--disturb",
            kind,
            "--out",
            out.to_str().unwrap(),
        ][..],
        extra,
    ]
    .concat();
    let o = must(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    report(out)
}

#[test]
fn every_kind_disturbs_every_episode_and_the_experts_recover() {
    let d = tempfile::tempdir().unwrap();
    for kind in ["knock-back", "pre-flipped", "drop", "nudge"] {
        let r = disturbed_eval(kind, "1", &d.path().join(kind), &[]);
        let all = &r["disturbed"];
        assert_eq!(all["drawn"], 4, "{kind}: {all}");
        assert_eq!(
            all["episodes"], 4,
            "{kind}: every episode reached the moment: {all}"
        );
        assert_eq!(all["per_kind"][kind]["episodes"], 4, "{kind}: {all}");
        for e in r["episode_results"].as_array().unwrap() {
            let done = &e["disturbance"];
            assert_eq!(done["kind"], kind);
            let step = done["step"].as_u64().expect("disturbed");
            // Pre-flipped changes the start; the others come once the skill they undo is done.
            assert_eq!(step == 0, kind == "pre-flipped", "{kind}: {done}");
            // An expert episode takes the task up again from the disturbance: it runs on
            // past it, however it ends.
            assert!(e["total_steps"].as_u64().unwrap() > step, "{kind}: {e}");
        }
        // The experts recover from what they are shown recovering from.
        assert!(all["completed"].as_u64().unwrap() >= 3, "{kind}: {all}");
    }
}

#[test]
fn a_disturbed_run_reproduces_and_a_rate_draws_some_episodes() {
    let d = tempfile::tempdir().unwrap();
    let extra = ["--disturb-rate", "0.5"];
    let a = disturbed_eval("drop,nudge", "3", &d.path().join("a"), &extra);
    let b = disturbed_eval("drop,nudge", "3", &d.path().join("b"), &extra);
    assert_eq!(a["episode_results"], b["episode_results"]);
    let drawn = a["disturbed"]["drawn"].as_u64().unwrap();
    assert!((1..12).contains(&drawn), "{drawn} of 12 drawn at rate 0.5");
    let undisturbed = a["episode_results"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e.get("disturbance").is_none())
        .count() as u64;
    assert_eq!(drawn + undisturbed, 12);
}

#[test]
fn the_model_reports_what_progss_redid_and_the_baseline_sits_beside_it() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("eval");
    let root = repo_root();
    let model = |m: &str| root.join("models").join(m).to_str().unwrap().to_string();
    let (must_model, single) = (model("base"), model("single-head"));
    let o = must(&[
        "eval",
        "--task",
        "tasks/pick-n-pack.toml",
        "--policy",
        "model",
        "--model",
        &must_model,
        "--model",
        &single,
        "--episodes-per-goal",
        "1",
        "--disturb",
        "pre-flipped",
        "--videos",
        "1",
        "--plots",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = report(&out);
    assert_eq!(r["disturbed"]["episodes"], 4, "{}", r["disturbed"]);
    // MuST's selector is accounted for; the single head has none to account for.
    assert!(r["disturbed"]["responded"].is_u64(), "{}", r["disturbed"]);
    assert!(r["choices"]["flip"]["skipped"].is_u64(), "{}", r["choices"]);
    let base = &r["baselines"][0];
    assert_eq!(base["disturbed"]["episodes"], 4);
    assert!(base["disturbed"].get("responded").is_none());
    assert!(r["comparisons"][0]["disturbed_p"]["pre-flipped"].is_f64());
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Disturbed episodes"), "{md}");
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("<h2>Disturbed episodes</h2>"));
    assert!(out.join("plots/must-00-top-left.png").is_file());
    assert!(out.join("videos/must-00-top-left.gif").is_file());
}

/// The shipped MuST on four nudged episodes (seed 7104, one a goal), with the report's
/// per-episode entries, under `extra` flags.
fn nudged_must(out: &std::path::Path, extra: &[&str]) -> Vec<serde_json::Value> {
    let model = repo_root().join("models/default");
    let must_flags = [
        "--policy",
        "model",
        "--model",
        model.to_str().unwrap(),
        "--seed",
        "7104",
        "--videos",
        "0",
        "--plots",
        "0",
    ];
    let r = disturbed_eval("nudge", "1", out, &[&must_flags[..], extra].concat());
    r["episode_results"].as_array().unwrap().clone()
}

#[test]
fn the_stall_watchdog_takes_a_lost_push_back_and_the_task_is_then_done() {
    // On these episodes a learnt push redo drives the tool to the workspace's edge (seen
    // when they were chosen for this test): the watchdog rewinds it, and an episode that
    // fails without the watchdog completes with it.
    let d = tempfile::tempdir().unwrap();
    let with = nudged_must(&d.path().join("with"), &[]);
    let without = nudged_must(&d.path().join("without"), &["--rewind-after", "0"]);
    let saved = with
        .iter()
        .zip(&without)
        .filter(|(w, o)| {
            w["rewinds"].as_u64().unwrap_or(0) > 0
                && w["completed"] == true
                && o["completed"] == false
        })
        .count();
    assert!(saved >= 1, "{with:?}");
    assert!(without.iter().all(|o| o.get("rewinds").is_none()));
    let md = std::fs::read_to_string(d.path().join("with/report.md")).unwrap();
    assert!(md.contains("The watchdog rewound the tool in"), "{md}");
}

#[test]
fn collect_records_each_disturbed_run_as_an_episode_of_its_own() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("ds");
    let o = must(&[
        "collect",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes",
        "4",
        "--seed",
        "3",
        "--disturb",
        "knock-back,nudge",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset.json")).unwrap()).unwrap();
    let episodes = m["episodes"].as_array().unwrap();
    let disturbed: Vec<_> = episodes
        .iter()
        .filter(|e| e.get("disturbed").is_some())
        .collect();
    assert_eq!(episodes.len() - disturbed.len(), 4, "{m}");
    assert!(!disturbed.is_empty(), "{m}");
    for e in &disturbed {
        let kind = e["disturbed"].as_str().unwrap();
        assert!(["knock-back", "nudge"].contains(&kind), "{e}");
        let whole = episodes
            .iter()
            .find(|w| w["seed"] == e["seed"] && w.get("disturbed").is_none())
            .unwrap();
        // Recorded from the disturbance on: a nudge's run is push's redo alone, shorter
        // than the whole episode of its seed (a knock-back's redoes flip from wherever the
        // tool was, and may run longer).
        if kind == "nudge" {
            assert!(
                e["steps"].as_u64() < whole["steps"].as_u64(),
                "{e} vs {whole}"
            );
        }
    }
}

#[test]
fn bad_disturbances_are_named() {
    let d = tempfile::tempdir().unwrap();
    let eval = |task: &str, extra: &[&str]| {
        let out = d.path().join("r");
        let args = [
            &[
                "eval",
                "--task",
                task,
                "--episodes-per-goal",
                "1",
                "--out",
                out.to_str().unwrap(),
            ][..],
            extra,
        ]
        .concat();
        one_error(&must(&args))
    };
    let e = eval("tasks/pick-n-pack.toml", &["--disturb", "earthquake"]);
    assert!(e.contains("earthquake"), "{e}");
    let e = eval(
        "tasks/pick-n-pack.toml",
        &["--disturb", "drop", "--disturb-rate", "1.5"],
    );
    assert!(e.contains("--disturb-rate") && e.contains("1.5"), "{e}");
    let e = eval("tasks/pick-n-pack.toml", &["--disturb-rate", "0.5"]);
    assert!(e.contains("--disturb"), "{e}");
    // center-n-pack has no flip for knock-back to undo.
    let e = eval("tasks/center-n-pack.toml", &["--disturb", "knock-back"]);
    assert!(
        e.contains("knock-back") && e.contains("tasks/center-n-pack.toml"),
        "{e}"
    );
    assert!(!d.path().join("r").exists(), "a refused run writes nothing");
}
