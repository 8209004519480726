//! Per-skill regression: each built-in skill, from its own scene sampler, must meet the
//! floor its descriptor declares; and the experts chain through the whole task. Seeds here
//! are not the ones the README's measurements use.

use must::cell::Catalogue;
use must::episode::{EpisodeSpec, run_expert};
use must::eval::episode_seed;
use must::plugins::{Registry, default_plugin_dir};
use skill_api::Corner;

fn registry() -> Registry {
    let reg = Registry::discover(&[], default_plugin_dir().as_deref()).unwrap();
    assert!(reg.errors.is_empty(), "{:?}", reg.errors);
    reg
}

fn regress(skill: &str) {
    let reg = registry();
    let plugin = reg
        .get(skill)
        .unwrap_or_else(|| panic!("no plugin for {skill}"));
    let floor = plugin.descriptor.regression;
    let object = Catalogue::builtin().get("long-box").unwrap().spec.clone();
    let mut ok = 0;
    for i in 0..floor.episodes as u64 {
        let goal = Corner::ALL[i as usize % 4];
        let spec = EpisodeSpec {
            seed: episode_seed(424242, skill, goal, i),
            object: &object,
            goal,
            step_limit: 4000,
            hold_steps: 20,
            obs_stride: 1,
            perturbation: must::episode::Perturbation::NONE,
            redo: 0.0,
            camera: must::cell::CameraNoise::EXACT,
            scene: None,
            disturbance: None,
            finish: &[],
            region: None,
        };
        let out = run_expert(&[plugin], &spec, None);
        if out.completed {
            ok += 1;
        } else {
            eprintln!("{skill} seed {}: {:?}", spec.seed, out.failure);
        }
    }
    let rate = ok as f32 / floor.episodes as f32;
    assert!(
        rate >= floor.min_success,
        "{skill}: {ok}/{} below its floor {}",
        floor.episodes,
        floor.min_success
    );
}

#[test]
fn flip_meets_its_floor() {
    regress("flip");
}

#[test]
fn pick_meets_its_floor() {
    regress("pick");
}

#[test]
fn pack_meets_its_floor() {
    regress("pack");
}

#[test]
fn push_meets_its_floor() {
    regress("push");
}

#[test]
fn center_meets_its_floor() {
    regress("center");
}

#[test]
fn the_experts_chain_through_pick_n_pack_for_every_training_box() {
    let reg = registry();
    let seq: Vec<_> = ["flip", "pick", "pack", "push"]
        .iter()
        .map(|n| reg.get(n).unwrap())
        .collect();
    for object in Catalogue::builtin().all().iter().filter(|o| o.training) {
        let goal = Corner::BottomRight;
        let spec = EpisodeSpec {
            seed: episode_seed(31337, object.name(), goal, 0),
            object: &object.spec,
            goal,
            step_limit: 4000,
            hold_steps: 100,
            obs_stride: 1,
            perturbation: must::episode::Perturbation::NONE,
            redo: 0.0,
            camera: must::cell::CameraNoise::EXACT,
            scene: None,
            disturbance: None,
            finish: &[],
            region: None,
        };
        let out = run_expert(&seq, &spec, None);
        assert!(out.completed, "{}: {:?}", object.name(), out.failure);
        assert!(out.skills.iter().all(|s| s.completed));
        assert!(out.execution_steps.unwrap() > 100);
    }
}

/// `must regress` of a model folder into `out`: its exit code and report.
fn regress_model(
    model: &std::path::Path,
    out: &std::path::Path,
) -> (Option<i32>, serde_json::Value) {
    // The shipped suites: each skill from its sampler, then from where it took over in
    // the shipped model's recorded task episodes.
    let starts = must_tests::repo_root().join("tasks/handovers/shipped-default.jsonl");
    let o = must_tests::must(&[
        "regress",
        "--model",
        model.to_str().unwrap(),
        "--starts",
        starts.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string(out.join("report.json"))
        .unwrap_or_else(|e| panic!("no report ({e}): {}", must_tests::stderr(&o)));
    (o.status.code(), serde_json::from_str(&text).unwrap())
}

#[test]
fn every_skill_of_the_shipped_model_meets_its_floor_closed_loop() {
    let dir = tempfile::tempdir().unwrap();
    let model = must_tests::repo_root().join("models/default");
    let (code, report) = regress_model(&model, dir.path());
    let skills = report["skills"].as_object().unwrap();
    let names: Vec<&str> = skills.keys().map(String::as_str).collect();
    assert_eq!(names, ["center", "flip", "pack", "pick", "push"]);
    for (name, v) in skills {
        assert_eq!(v["passed"], true, "{name}: {v}");
        assert!(v["episodes"].as_u64().unwrap() >= 8, "{name}: {v}");
        assert!(v["handover_episodes"].as_u64().unwrap() >= 8, "{name}: {v}");
    }
    assert_eq!(code, Some(0));
}

/// A copy of the model in `src` at `to` with `skill`'s head weights zeroed.
fn damaged_copy(src: &std::path::Path, to: &std::path::Path, skill: &str) {
    must_tests::copy_tree(src, to);
    let head = to.join(format!("heads/{skill}.safetensors"));
    let zeroed: Vec<(String, tch::Tensor)> = tch::Tensor::read_safetensors(&head)
        .unwrap()
        .into_iter()
        .map(|(n, t)| (n, t.zeros_like()))
        .collect();
    tch::Tensor::write_safetensors(&zeroed, &head).unwrap();
}

#[test]
fn a_damaged_head_fails_its_own_suite_and_no_other() {
    let dir = tempfile::tempdir().unwrap();
    let src = must_tests::repo_root().join("models/default");
    let model = dir.path().join("damaged");
    // Pick's head weights zeroed: it now always predicts the mean action.
    damaged_copy(&src, &model, "pick");
    let (code, report) = regress_model(&model, &dir.path().join("r"));
    assert_eq!(code, Some(1), "{report}");
    for (name, v) in report["skills"].as_object().unwrap() {
        assert_eq!(v["passed"], name != "pick", "{name}: {v}");
    }
}

/// A head that regressed below its old model: `--against` fails it by Fisher's test even
/// where its floor would pass, and the old model run against itself fails nothing.
#[test]
fn regress_against_the_old_model_fails_a_skill_significantly_worse_and_no_other() {
    let dir = tempfile::tempdir().unwrap();
    let src = must_tests::repo_root().join("models/default");
    let model = dir.path().join("damaged");
    damaged_copy(&src, &model, "push");
    let run = |model: &std::path::Path, out: &str| {
        let out = dir.path().join(out);
        let o = must_tests::must(&[
            "regress",
            "--model",
            model.to_str().unwrap(),
            "--against",
            src.to_str().unwrap(),
            "--skill",
            "pick",
            "--skill",
            "push",
            "--episodes",
            "12",
            "--out",
            out.to_str().unwrap(),
        ]);
        let text = std::fs::read_to_string(out.join("report.json"))
            .unwrap_or_else(|e| panic!("no report ({e}): {}", must_tests::stderr(&o)));
        let report: serde_json::Value = serde_json::from_str(&text).unwrap();
        (o.status.code(), report)
    };
    let (code, report) = run(&model, "damaged");
    assert_eq!(code, Some(1), "{report}");
    let push = &report["skills"]["push"];
    assert_eq!(push["against"]["worse"], true, "{push}");
    assert!(push["against"]["p"].as_f64().unwrap() < 0.05, "{push}");
    assert_eq!(report["skills"]["pick"]["against"]["worse"], false);
    assert_eq!(report["skills"]["pick"]["passed"], true);
    let (code, report) = run(&src, "same");
    assert_eq!(code, Some(0), "{report}");
    for (name, v) in report["skills"].as_object().unwrap() {
        assert_eq!(v["against"]["worse"], false, "{name}: {v}");
        assert_eq!(v["against"]["successes"], v["successes"], "{name}: {v}");
    }
}

/// `--starts` replays an eval's hand-overs after the sampled episodes, and counts them.
#[test]
fn regress_replays_recorded_hand_overs() {
    let dir = tempfile::tempdir().unwrap();
    let eval = dir.path().join("eval");
    let o = must_tests::must(&[
        "eval",
        "--task",
        must_tests::repo_root()
            .join("tasks/pick-n-pack.toml")
            .to_str()
            .unwrap(),
        "--policy",
        "model",
        "--model",
        must_tests::repo_root()
            .join("models/default")
            .to_str()
            .unwrap(),
        "--episodes-per-goal",
        "1",
        "--videos",
        "0",
        "--plots",
        "0",
        "--out",
        eval.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", must_tests::stderr(&o));
    let handovers = std::fs::read_to_string(eval.join("handovers.jsonl")).unwrap();
    let skills: Vec<String> = handovers
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["skill"].to_string())
        .collect();
    // Four episodes, each handing over to flip (its start), pick, pack and push once.
    assert_eq!(skills.len(), 16, "{handovers}");
    let out = dir.path().join("r");
    let o = must_tests::must(&[
        "regress",
        "--model",
        must_tests::repo_root()
            .join("models/default")
            .to_str()
            .unwrap(),
        "--skill",
        "push",
        "--episodes",
        "3",
        "--starts",
        eval.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string(out.join("report.json"))
        .unwrap_or_else(|e| panic!("no report ({e}): {}", must_tests::stderr(&o)));
    let report: serde_json::Value = serde_json::from_str(&text).unwrap();
    let push = &report["skills"]["push"];
    assert_eq!(push["episodes"], 6, "{push}");
    assert_eq!(push["handover_episodes"], 3, "{push}");
}
