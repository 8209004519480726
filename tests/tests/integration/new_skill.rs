//! `must new-skill` writes a crate that builds outside this workspace against skill-api
//! alone; the host discovers its plugin, and `must expand` trains it.

use must_tests::*;

#[test]
fn a_new_skill_builds_outside_the_workspace_loads_and_expands() {
    let dir = tempfile::tempdir().unwrap();
    let krate = dir.path().join("lift");
    let o = must(&["new-skill", "lift", "--dir", krate.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("cargo build --release"));
    for f in ["Cargo.toml", "src/lib.rs", "task.toml", "README.md"] {
        assert!(krate.join(f).exists(), "{f}");
    }
    let plugins = build_outside(&krate, "new-skill");
    let p = plugins.to_str().unwrap();

    let o = must(&["skills", "--plugins", p, "--model", "models/base", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let lift = v["skills"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "lift")
        .expect("lift is listed");
    assert_eq!(lift["head"], "untrained");

    let task = krate.join("task.toml");
    let out = dir.path().join("with-lift");
    let o = must(&[
        "expand",
        "--model",
        "models/base",
        "--skill",
        "lift",
        "--task",
        task.to_str().unwrap(),
        "--plugins",
        p,
        "--episodes",
        "3",
        "--steps",
        "20",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    let o = must(&[
        "skills",
        "--plugins",
        p,
        "--model",
        out.to_str().unwrap(),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let heads: Vec<(&str, &str)> = v["skills"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["name"].as_str().unwrap(), s["head"].as_str().unwrap()))
        .collect();
    assert!(heads.contains(&("lift", "expanded")), "{heads:?}");
    assert!(heads.contains(&("pick", "trained")), "{heads:?}");
}

#[test]
fn a_bad_name_or_a_full_folder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let o = must(&[
        "new-skill",
        "Lift",
        "--dir",
        dir.path().join("x").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("`Lift`"), "{}", stderr(&o));
    std::fs::write(dir.path().join("keep"), "mine").unwrap();
    let o = must(&["new-skill", "lift", "--dir", dir.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("not empty"), "{}", stderr(&o));
}
