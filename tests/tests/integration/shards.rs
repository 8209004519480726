//! Sharded runs: `--shard I/N` on collect, eval and regress, joined by `must merge`, give
//! exactly what the unsharded run gives; and the cluster files under deploy/ are valid and
//! their merge step works on local shards.

use std::path::Path;

use must_tests::*;

fn run_ok(args: &[&str]) -> std::process::Output {
    let o = must(args);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
    o
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Every tensor of every episode, and the metadata, by name.
fn tensors(file: &Path) -> Vec<(String, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.shape().to_vec(), v.data().to_vec()))
        .collect();
    out.sort();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta: Vec<_> = meta
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    meta.sort();
    out.push((
        "__metadata__".into(),
        vec![],
        format!("{meta:?}").into_bytes(),
    ));
    out
}

#[test]
fn merged_collection_shards_equal_the_whole_collection_tensor_for_tensor() {
    let d = tempfile::tempdir().unwrap();
    let p = |n: &str| d.path().join(n).to_str().unwrap().to_string();
    let base = [
        "collect",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes",
        "5",
        "--seed",
        "7",
    ];
    run_ok(&[&base[..], &["--out", &p("whole")]].concat());
    // Given out of order: the merge orders them by index.
    for i in [2, 0, 1] {
        let shard = format!("{i}/3");
        run_ok(
            &[
                &base[..],
                &["--shard", &shard, "--out", &p(&format!("s{i}"))],
            ]
            .concat(),
        );
    }
    let o = must(&[
        "train",
        "--data",
        &p("s0"),
        "--out",
        &p("m"),
        "--steps",
        "1",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        error_lines(&o)[0].contains("must merge"),
        "{:?}",
        error_lines(&o)
    );
    run_ok(&["merge", "--out", &p("merged"), &p("s2"), &p("s0"), &p("s1")]);

    let (whole, merged) = (
        json(&d.path().join("whole/dataset.json")),
        json(&d.path().join("merged/dataset.json")),
    );
    assert_eq!(merged, whole);
    // The shards' longest executions differ, so the labels were recomputed, not copied.
    let shard_m: Vec<serde_json::Value> = (0..3)
        .map(|i| json(&d.path().join(format!("s{i}/dataset.json")))["skills"].clone())
        .collect();
    assert!(
        shard_m.iter().any(|m| *m != whole["skills"]),
        "a shard's M equals the whole run's in every shard"
    );
    for e in whole["episodes"].as_array().unwrap() {
        let f = e["file"].as_str().unwrap();
        assert_eq!(
            tensors(&d.path().join("merged").join(f)),
            tensors(&d.path().join("whole").join(f)),
            "{f}"
        );
    }
    // A missing shard, a repeated one and a whole dataset are refused by name.
    let o = must(&["merge", "--out", &p("bad"), &p("s0"), &p("s2")]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        error_lines(&o)[0].contains("shard 1/3 is missing"),
        "{:?}",
        error_lines(&o)
    );
    let o = must(&["merge", "--out", &p("bad"), &p("s0"), &p("whole")]);
    assert!(
        error_lines(&o)[0].contains("not a shard"),
        "{:?}",
        error_lines(&o)
    );
    assert!(!d.path().join("bad").exists());
}

#[test]
fn merged_eval_shards_equal_the_whole_report_episode_for_episode() {
    let d = tempfile::tempdir().unwrap();
    let p = |n: &str| d.path().join(n).to_str().unwrap().to_string();
    for policy in [
        &["--policy", "expert"][..],
        &[
            "--policy",
            "model",
            "--model",
            "models/default",
            "--model",
            "models/single-head",
            "--device",
            "cpu",
        ][..],
    ] {
        let base = [
            &[
                "eval",
                "--task",
                "tasks/pick-n-pack.toml",
                "--episodes-per-goal",
                "1",
                "--seed",
                "31",
            ][..],
            policy,
        ]
        .concat();
        run_ok(&[&base[..], &["--out", &p("whole")]].concat());
        for i in 0..3 {
            run_ok(
                &[
                    &base[..],
                    &["--shard", &format!("{i}/3"), "--out", &p(&format!("e{i}"))],
                ]
                .concat(),
            );
        }
        run_ok(&["merge", "--out", &p("merged"), &p("e0"), &p("e1"), &p("e2")]);
        let (whole, merged) = (
            json(&d.path().join("whole/report.json")),
            json(&d.path().join("merged/report.json")),
        );
        assert_eq!(merged, whole, "{policy:?}");
        assert_eq!(
            std::fs::read_to_string(d.path().join("merged/report.md")).unwrap(),
            std::fs::read_to_string(d.path().join("whole/report.md")).unwrap()
        );
        assert_eq!(
            std::fs::read_to_string(d.path().join("merged/report.html")).unwrap(),
            std::fs::read_to_string(d.path().join("whole/report.html")).unwrap()
        );
        for f in merged["figures"].as_array().into_iter().flatten() {
            let file = f["file"].as_str().unwrap();
            assert!(
                d.path().join("merged").join(file).is_file(),
                "{file} was not copied"
            );
        }
        for n in ["whole", "merged", "e0", "e1", "e2"] {
            let _ = std::fs::remove_dir_all(d.path().join(n));
        }
    }
}

#[test]
fn merged_regress_shards_give_the_whole_verdict() {
    let d = tempfile::tempdir().unwrap();
    let p = |n: &str| d.path().join(n).to_str().unwrap().to_string();
    let base = [
        "regress",
        "--model",
        "models/default",
        "--skill",
        "pick",
        "--skill",
        "flip",
        "--episodes",
        "2",
    ];
    let whole = must(&[&base[..], &["--out", &p("whole")]].concat());
    for i in 0..3 {
        let o = run_ok(
            &[
                &base[..],
                &["--shard", &format!("{i}/3"), "--out", &p(&format!("r{i}"))],
            ]
            .concat(),
        );
        assert!(stdout(&o).contains("must merge"), "{}", stdout(&o));
    }
    let merged = must(&["merge", "--out", &p("merged"), &p("r0"), &p("r1"), &p("r2")]);
    assert_eq!(merged.status.code(), whole.status.code());
    assert_eq!(
        json(&d.path().join("merged/report.json")),
        json(&d.path().join("whole/report.json"))
    );
}

#[test]
fn the_cluster_files_are_valid_and_their_merge_step_runs_on_local_shards() {
    let root = repo_root();
    for f in [
        "deploy/kubernetes/eval-shards.yaml",
        "deploy/kubernetes/merge.yaml",
    ] {
        let text = std::fs::read_to_string(root.join(f)).unwrap();
        let docs =
            yaml_rust2::YamlLoader::load_from_str(&text).unwrap_or_else(|e| panic!("{f}: {e}"));
        let job = &docs[0];
        assert_eq!(job["apiVersion"].as_str(), Some("batch/v1"), "{f}");
        assert_eq!(job["kind"].as_str(), Some("Job"), "{f}");
        assert_eq!(
            job["spec"]["template"]["spec"]["restartPolicy"].as_str(),
            Some("Never"),
            "{f}"
        );
        let container = &job["spec"]["template"]["spec"]["containers"][0];
        assert!(container["image"].as_str().is_some(), "{f}");
        if f.ends_with("eval-shards.yaml") {
            // What an Indexed Job needs, and the shard index taken from it.
            let spec = &job["spec"];
            assert_eq!(spec["completionMode"].as_str(), Some("Indexed"));
            let n = spec["completions"].as_i64().expect("completions");
            let args = container["args"][0].as_str().unwrap();
            assert!(args.contains("SHARD=\"$JOB_COMPLETION_INDEX\""), "{args}");
            assert!(args.contains(&format!("SHARDS={n}")), "{args}");
        }
    }
    for script in [
        "deploy/slurm/eval-shards.sh",
        "deploy/run-shard.sh",
        "deploy/merge-shards.sh",
    ] {
        let o = std::process::Command::new("bash")
            .arg("-n")
            .arg(root.join(script))
            .output()
            .unwrap();
        assert!(o.status.success(), "{script}: {}", stderr(&o));
    }
    let slurm = std::fs::read_to_string(root.join("deploy/slurm/eval-shards.sh")).unwrap();
    assert!(
        slurm.contains("#SBATCH --array=0-3") && slurm.contains("SHARD=\"$SLURM_ARRAY_TASK_ID\"")
    );

    // The documented shard and merge steps, on this machine: two expert-eval shards.
    let d = tempfile::tempdir().unwrap();
    let results = d.path().to_str().unwrap();
    let must = must_bin();
    for i in 0..2 {
        let o = std::process::Command::new("bash")
            .arg("-c")
            .arg(format!(
                "\"$MUST\" eval --task tasks/pick-n-pack.toml --episodes-per-goal 1 --seed 5 --shard {i}/2 --out \"$RESULTS/shard-{i}\""
            ))
            .env("MUST", &must)
            .env("RESULTS", results)
            .current_dir(&root)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let o = std::process::Command::new("bash")
        .arg("deploy/merge-shards.sh")
        .env("MUST", &must)
        .env("RESULTS", results)
        .current_dir(&root)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let merged = json(&d.path().join("merged/report.json"));
    assert_eq!(merged["episodes"], 4);
    assert!(merged.get("shard").is_none());
}

/// A stopped shard is refused by name, and shards that lost episodes to plugin faults merge
/// with the whole run's exit status (3), not 0.
#[test]
fn merge_refuses_a_stopped_shard_and_keeps_the_fault_status() {
    let d = tempfile::tempdir().unwrap();
    let p = |n: &str| d.path().join(n).to_str().unwrap().to_string();
    let base = [
        "eval",
        "--task",
        "tasks/pick-n-pack.toml",
        "--policy",
        "expert",
        "--episodes-per-goal",
        "1",
        "--seed",
        "31",
    ];
    for i in 0..2 {
        run_ok(
            &[
                &base[..],
                &["--shard", &format!("{i}/2"), "--out", &p(&format!("e{i}"))],
            ]
            .concat(),
        );
    }
    let edit = |shard: &str, f: &dyn Fn(&mut serde_json::Value)| {
        let path = d.path().join(shard).join("report.json");
        let mut v = json(&path);
        f(&mut v);
        std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    };
    edit("e1", &|v| {
        v["episode_results"][0]["plugin_fault"] = serde_json::json!(true)
    });
    let o = must_tests::must(&["merge", "--out", &p("merged"), &p("e0"), &p("e1")]);
    assert_eq!(o.status.code(), Some(3), "{}", must_tests::stderr(&o));
    edit("e0", &|v| {
        v["stopped"] = serde_json::json!("a plugin call hung")
    });
    let o = must_tests::must(&["merge", "--out", &p("merged2"), &p("e0"), &p("e1")]);
    assert_eq!(o.status.code(), Some(2));
    let e = must_tests::error_lines(&o);
    assert!(
        e.len() == 1 && e[0].contains("e0") && e[0].contains("stopped"),
        "{e:?}"
    );
}
