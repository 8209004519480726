//! The skill contract grows without refusing the plugins built before: a plugin built
//! against a frozen copy of skill-api 1.0 (`tests/fixtures/contract-1.0`) loads and runs in
//! this host (skill-api 1.1), and what 1.1 added (the episode's context) reaches a plugin
//! built against 1.1.

use std::path::Path;

use must_tests::*;

fn task(dir: &Path, skill: &str) -> String {
    let path = dir.join(format!("{skill}.toml"));
    std::fs::write(
        &path,
        format!(
            "name='{skill}'\nsequence=['{skill}']\ngoals=['top-left','bottom-right']\nobjects=['long-box']\nstep_limit=600\nhold_steps=5\n"
        ),
    )
    .unwrap();
    path.to_str().unwrap().to_string()
}

fn expert_completion(task: &str, plugins: &str, out: &Path) -> f64 {
    let o = must(&[
        "eval",
        "--task",
        task,
        "--policy",
        "expert",
        "--plugins",
        plugins,
        "--episodes-per-goal",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    report["task_completion"].as_f64().unwrap()
}

#[test]
fn a_plugin_built_against_the_frozen_1_0_contract_loads_and_runs() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("contract-1.0");
    copy_tree(&repo_root().join("tests/fixtures/contract-1.0"), &src);
    let plugins = build_outside(&src, "contract-1.0");
    let p = plugins.to_str().unwrap();

    let o = must(&["skills", "--plugins", p, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let api = |name: &str| {
        v["skills"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == name)
            .unwrap_or_else(|| panic!("{name} is not listed: {v}"))["api_version"]
            .clone()
    };
    assert_eq!(api("legacy"), "1.0");
    assert_eq!(api("pick"), skill_api::API_VERSION.to_string());
    const {
        assert!(
            skill_api::API_VERSION.minor > 0,
            "the contract has grown since 1.0"
        )
    };

    let completion = expert_completion(&task(dir.path(), "legacy"), p, &dir.path().join("r"));
    assert_eq!(completion, 1.0);
}

#[test]
fn the_1_1_context_reaches_a_1_1_plugin() {
    // `odd` succeeds only once the host has told it the object's mass (0.25 kg).
    let dir = tempfile::tempdir().unwrap();
    let plugins = dir.path().join("plugins");
    std::fs::create_dir(&plugins).unwrap();
    copy_lib("fixture_odd_head", &plugins, "libodd.so");
    let completion = expert_completion(
        &task(dir.path(), "odd"),
        plugins.to_str().unwrap(),
        &dir.path().join("r"),
    );
    assert_eq!(completion, 1.0);
}
