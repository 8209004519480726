//! The closed loop under the shipped models: `must eval --policy model` with a baseline writes
//! the report the README describes, with ProGSS's choices and where the object ended.

use must_tests::*;

/// pick-n-pack with the long box, the goals given and a short step limit, as `task.toml`
/// in `dir`.
fn short_task(dir: &std::path::Path, goals: &str, step_limit: u32) -> std::path::PathBuf {
    let task = dir.join("task.toml");
    std::fs::write(
        &task,
        format!(
            "name = \"short\"\nsequence = [\"flip\", \"pick\", \"pack\", \"push\"]\n\
             goals = [{goals}]\nobjects = [\"long-box\"]\nstep_limit = {step_limit}\nhold_steps = 100\n"
        ),
    )
    .unwrap();
    task
}

/// `must eval` of `model` on `task` (paths as the command takes them): two episodes a goal
/// on seed 1000, no animations or plots, into `out` with `extra` options. Its report.
fn quiet_eval(task: &str, model: &str, out: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let args = [
        &[
            "eval",
            "--task",
            task,
            "--policy",
            "model",
            "--model",
            model,
            "--episodes-per-goal",
            "2",
            "--seed",
            "1000",
            "--videos",
            "0",
            "--plots",
            "0",
            "--out",
            out.to_str().unwrap(),
        ][..],
        extra,
    ]
    .concat();
    let o = must(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

#[test]
fn a_model_eval_reports_choices_progress_and_where_the_object_ended() {
    let d = tempfile::tempdir().unwrap();
    // One goal and a short step limit keep it quick: what is checked is the report, not
    // whether a task is done (none can be in 400 steps).
    let task = short_task(d.path(), "\"top-left\"", 400);
    let out = d.path().join("eval");
    let root = repo_root();
    let o = must(&[
        "eval",
        "--task",
        task.to_str().unwrap(),
        "--policy",
        "model",
        "--model",
        root.join("models/default").to_str().unwrap(),
        "--model",
        root.join("models/single-head").to_str().unwrap(),
        "--episodes-per-goal",
        "2",
        "--seed",
        "1000",
        "--infer-every",
        "10",
        "--threshold",
        "pack=0.99",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    // The report says how the loop ran: ProGSS's θ per skill, the override in place.
    let lp = &report["closed_loop"];
    assert_eq!(lp["infer_every"], 10, "{lp}");
    let theta = |s: &str| lp["thresholds"][s].as_f64().unwrap();
    assert!((theta("pack") - 0.99).abs() < 1e-6 && (theta("flip") - 0.97).abs() < 1e-6);
    let base = &report["baselines"][0]["closed_loop"];
    assert!(
        base["thresholds"].is_null(),
        "a single head has no selector: {base}"
    );
    let sequence = ["flip", "pick", "pack", "push"];
    let episodes = report["episode_results"].as_array().unwrap();
    assert_eq!(episodes.len(), 2);
    for e in episodes {
        let inferences = e["inferences"].as_array().unwrap();
        // One inference every 10 steps of the episode.
        let steps = e["total_steps"].as_u64().unwrap();
        assert_eq!(inferences.len() as u64, steps.div_ceil(10), "{e}");
        for i in inferences {
            let rho = i["progress"].as_array().unwrap();
            assert_eq!(rho.len(), 4);
            assert!(
                rho.iter()
                    .all(|r| (0.0..=1.0).contains(&r.as_f64().unwrap()))
            );
            // ProGSS's choice is a skill of the sequence, or none once all are done.
            assert!(
                i["chosen"].is_null() || sequence.contains(&i["chosen"].as_str().unwrap()),
                "{i}"
            );
        }
        // The first inference sees a fresh scene: nothing done, so ProGSS runs flip.
        assert_eq!(inferences[0]["chosen"], "flip");
        let end = &e["final_object"];
        let gaps = end["corner_gaps_cm"].as_array().unwrap();
        assert!(
            gaps.iter().all(|g| g.as_f64().unwrap().is_finite()),
            "{end}"
        );
        assert!((0.0..=45.0).contains(&end["off_square_deg"].as_f64().unwrap()));
        assert!((0.0..=90.0).contains(&end["tilt_deg"].as_f64().unwrap()));
    }
    // The baseline ran on the same episodes, with no selector.
    let base = &report["baselines"][0];
    assert!(base["policy"].as_str().unwrap().starts_with("single-head"));
    for (a, b) in episodes
        .iter()
        .zip(base["episode_results"].as_array().unwrap())
    {
        assert_eq!(a["seed"], b["seed"]);
        assert!(b["inferences"][0]["chosen"].is_null());
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("from the goal corner's walls"), "{md}");
    let plots = std::fs::read_dir(out.join("plots")).unwrap().count();
    assert!(plots >= 2, "{plots} progress plots");
    html_references_only_files_that_exist_and_animations_decode(&out, &report);
}

/// `report.html` links only files that exist beside it, and each animation decodes with one
/// frame per inference of its episode.
fn html_references_only_files_that_exist_and_animations_decode(
    out: &std::path::Path,
    report: &serde_json::Value,
) {
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    let mut linked = Vec::new();
    for attr in ["src=\"", "href=\""] {
        for part in html.split(attr).skip(1) {
            let target = part.split('"').next().unwrap();
            assert!(
                !target.contains("://"),
                "the page reaches outside: {target}"
            );
            assert!(
                out.join(target).is_file(),
                "report.html links {target}, which is missing"
            );
            linked.push(target.to_string());
        }
    }
    assert!(
        html.contains("<table>") && html.contains("single-head"),
        "the table with the baseline"
    );
    let mut animations = 0;
    for r in std::iter::once(report).chain(report["baselines"].as_array().unwrap()) {
        for f in r["figures"].as_array().unwrap() {
            let file = f["file"].as_str().unwrap();
            assert!(
                linked.iter().any(|l| l == file),
                "{file} is not on the page"
            );
            let Some(frames) = f["frames"].as_u64() else {
                continue;
            };
            let episode = r["episode_results"]
                .as_array()
                .unwrap()
                .iter()
                .find(|e| e["seed"] == f["seed"])
                .unwrap();
            assert_eq!(
                frames as usize,
                episode["inferences"].as_array().unwrap().len(),
                "{file}"
            );
            let mut decoder = gif::DecodeOptions::new()
                .read_info(std::fs::File::open(out.join(file)).unwrap())
                .unwrap();
            let mut decoded = 0;
            while decoder.read_next_frame().unwrap().is_some() {
                decoded += 1;
            }
            assert_eq!(decoded, frames, "{file} decodes with its frame count");
            animations += 1;
        }
    }
    // The default: the first two episodes of each model.
    assert_eq!(animations, 4);
}

/// How many of a report's episodes completed the task.
fn completed(report: &serde_json::Value) -> usize {
    report["episode_results"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["completed"] == true)
        .count()
}

/// The shipped MuST still does the main task: a few fixed episodes against a floor, so a
/// change that breaks the closed loop fails here rather than only in the README's figures.
#[test]
fn the_shipped_must_completes_most_fixed_main_job_episodes() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("eval");
    let report = quiet_eval("tasks/pick-n-pack.toml", "models/default", &out, &[]);
    let done = completed(&report);
    // 8/8 on the machine the README's figures come from; 6 leaves room for another CPU's
    // rounding, none for a broken loop.
    assert!(
        done >= 6,
        "the shipped MuST completed {done} of 8 fixed episodes"
    );
}

/// The shipped multi-sequence MuST still chooses and carries out both orderings from the
/// centre (ProGSS over its map, flip's, pick's and pack's own progress outputs): a change to
/// the selector, the map or the outputs' reading fails here.
#[test]
fn the_shipped_multi_sequence_model_runs_both_orderings() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("eval");
    let report = quiet_eval(
        "tasks/multi-sequence.toml",
        "models/multi-sequence",
        &out,
        &[],
    );
    let done = completed(&report);
    // 8/8 on the machine the README's figures come from.
    assert!(done >= 6, "completed {done} of 8 fixed episodes");
    let centre = &report["sequences"]["centre"];
    for ordering in ["flip>pick>pack", "pick>pack>flip"] {
        let n = centre[ordering]["completed"].as_u64().unwrap_or(0);
        assert!(n >= 1, "no centre episode completed {ordering}: {centre}");
    }
}

/// Episodes share forward passes within their block of the run, so a run resumed from an
/// episode log with episodes of a block missing (as a killed run leaves it) reruns that
/// block and gives the uninterrupted run's report, episode for episode.
#[test]
fn a_resumed_model_eval_gives_the_uninterrupted_report_at_the_default_batch() {
    let d = tempfile::tempdir().unwrap();
    let task = short_task(d.path(), "\"top-left\", \"bottom-right\"", 300);
    let model = repo_root().join("models/default");
    let eval = |out: &std::path::Path, extra: &[&str]| {
        quiet_eval(task.to_str().unwrap(), model.to_str().unwrap(), out, extra)
    };
    let whole = d.path().join("whole");
    let uninterrupted = eval(&whole, &[]);
    // A run killed with its first episodes logged: keep the header and two of four.
    let cut = d.path().join("cut");
    std::fs::create_dir_all(cut.join("episodes")).unwrap();
    let log = std::fs::read_to_string(whole.join("episodes/model-0.jsonl")).unwrap();
    let kept: Vec<&str> = log.lines().take(3).collect();
    assert_eq!(kept.len(), 3, "a header and episodes: {log}");
    std::fs::write(cut.join("episodes/model-0.jsonl"), kept.join("\n") + "\n").unwrap();
    assert_eq!(eval(&cut, &["--resume"]), uninterrupted);
}

/// Under the plain-Rust engine (the default on a CPU) a row's numbers do not depend on the
/// rows beside it and episodes run from one queue, handed on in plan order: every batch
/// setting gives the same report and the same episodes in the log, line for line.
#[test]
fn the_plain_rust_engine_gives_every_batch_the_same_report_and_log() {
    let d = tempfile::tempdir().unwrap();
    let task = short_task(d.path(), "\"top-left\", \"bottom-right\"", 300);
    let model = repo_root().join("models/default");
    let run = |name: &str, batch: &str| {
        let out = d.path().join(name);
        let extra = ["--inference", "native", "--batch", batch];
        let report = quiet_eval(
            task.to_str().unwrap(),
            model.to_str().unwrap(),
            &out,
            &extra,
        );
        let log = std::fs::read_to_string(out.join("episodes/model-0.jsonl")).unwrap();
        // The header records the options the run was given (the batch among them).
        let episodes: Vec<String> = log.lines().skip(1).map(str::to_string).collect();
        (report, episodes)
    };
    let (one, one_log) = run("one", "1");
    let (three, three_log) = run("three", "3");
    assert_eq!(one_log.len(), 4, "every episode logged: {one_log:?}");
    assert_eq!(one, three);
    assert_eq!(one_log, three_log);
}
