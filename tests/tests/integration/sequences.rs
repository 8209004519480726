//! Tasks demonstrated in several sequences (the paper's Alg. 1 and Table IV): the experts
//! run each region's orderings from their starts, the report counts them by region and
//! ordering, a dataset keeps each episode's ordering and joins with another task's, and a
//! map of the sequences is made from it.

use must_tests::*;

fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn the_experts_run_every_ordering_of_multi_sequence_pick_n_pack() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("eval");
    let o = must(&[
        "eval",
        "--task",
        "tasks/multi-sequence.toml",
        "--episodes-per-goal",
        "4",
        "--seed",
        "7000",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("Sequences by start region"),
        "{}",
        stdout(&o)
    );
    let r = json(&out.join("report.json"));
    let seq = &r["sequences"];
    // From the centre both orderings ran; from the edge only flip first, as listed.
    assert!(
        seq["centre"]["flip>pick>pack"]["episodes"]
            .as_u64()
            .unwrap()
            > 0,
        "{seq}"
    );
    assert!(
        seq["centre"]["pick>pack>flip"]["episodes"]
            .as_u64()
            .unwrap()
            > 0,
        "{seq}"
    );
    assert_eq!(seq["edge"].as_object().unwrap().len(), 1, "{seq}");
    let episodes: u64 = ["centre", "edge"]
        .iter()
        .flat_map(|r| seq[r].as_object().unwrap().values())
        .map(|t| t["episodes"].as_u64().unwrap())
        .sum();
    assert_eq!(episodes, 16);
    // The experts complete nearly all of them, picking a standing box and flipping it
    // down in the packing tote included (197/200 over 200 episodes).
    assert!(
        r["task_completion"].as_f64().unwrap() >= 0.8,
        "{}",
        r["task_completion"]
    );
    for e in r["episode_results"].as_array().unwrap() {
        assert!(e["start"]["region"].is_string(), "{e}");
        assert_eq!(e["start"]["ordering"].as_array().unwrap().len(), 3, "{e}");
    }
}

#[test]
fn a_dataset_keeps_each_ordering_joins_with_pick_n_pack_and_maps_its_sequences() {
    let d = tempfile::tempdir().unwrap();
    let ms = d.path().join("ms");
    let pnp = d.path().join("pnp");
    for (task, out, n) in [
        ("tasks/multi-sequence.toml", &ms, "12"),
        ("tasks/pick-n-pack.toml", &pnp, "2"),
    ] {
        // Seed 6: 9 episodes flip first, 3 pick first.
        let o = must(&[
            "collect",
            "--task",
            task,
            "--episodes",
            n,
            "--seed",
            "6",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let m = json(&ms.join("dataset.json"));
    let orderings: std::collections::HashSet<String> = m["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["sequence"].to_string())
        .collect();
    assert!(orderings.len() >= 2, "{orderings:?}");

    // Joined: the skills united, pick-n-pack's episodes run its own sequence, and every
    // multi-sequence step reads push as done (ρ = 1: not in its task).
    let joined = d.path().join("joined");
    let o = must(&[
        "join",
        "--out",
        joined.to_str().unwrap(),
        ms.to_str().unwrap(),
        pnp.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let j = json(&joined.join("dataset.json"));
    let names: Vec<&str> = j["skills"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["flip", "pick", "pack", "push"]);
    let ds = must::dataset::Dataset::open(&joined).unwrap();
    let n_ms = m["episodes"].as_array().unwrap().len();
    for i in 0..ds.manifest.episodes.len() {
        let e = ds.episode(i).unwrap();
        assert!(e.progress.iter().all(|row| row.len() == 4));
        if i < n_ms {
            assert!(e.progress.iter().all(|row| row[3] == 1.0), "episode {i}");
            assert!(e.skill.iter().all(|&k| k < 3));
        } else {
            assert_eq!(
                ds.manifest.episodes[i].sequence.as_deref(),
                Some(&[0, 1, 2, 3][..])
            );
            assert!(
                e.skill.contains(&3),
                "pick-n-pack's push steps keep their skill"
            );
        }
    }
    // A dataset of one ordering cannot give a map.
    let model = d.path().join("model");
    std::fs::create_dir(&model).unwrap();
    std::fs::copy(
        repo_root().join("models/default/model.toml"),
        model.join("model.toml"),
    )
    .unwrap();
    let o = must(&[
        "map-sequences",
        "--model",
        model.to_str().unwrap(),
        "--data",
        pnp.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("ordering"), "{}", stderr(&o));
    let o = must(&[
        "map-sequences",
        "--model",
        model.to_str().unwrap(),
        "--data",
        ms.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let map = json(&model.join("sequences/multi-sequence.json"));
    assert_eq!(map["orderings"].as_array().unwrap().len(), 2, "{map}");
    assert_eq!(
        map["points"].as_array().unwrap().len(),
        map["ordering_of"].as_array().unwrap().len()
    );
}

#[test]
fn a_multi_sequence_task_refuses_what_it_cannot_run() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("x");
    let o = must(&[
        "eval",
        "--task",
        "tasks/multi-sequence.toml",
        "--disturb",
        "knock-back",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("several sequences"), "{}", stderr(&o));
    let o = must(&[
        "collect",
        "--task",
        "tasks/multi-sequence.toml",
        "--redo",
        "0.5",
        "--episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--redo 0.5"), "{}", stderr(&o));
    // A model without a map of the task's sequences is named with the command that makes one.
    let model = d.path().join("model");
    copy_model_without_maps(&repo_root().join("models/default"), &model);
    let o = must(&[
        "eval",
        "--task",
        "tasks/multi-sequence.toml",
        "--policy",
        "model",
        "--model",
        model.to_str().unwrap(),
        "--episodes-per-goal",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("must map-sequences"), "{}", stderr(&o));
}

/// A copy of the model folder `from` at `to`, without its `sequences/`.
fn copy_model_without_maps(from: &std::path::Path, to: &std::path::Path) {
    for entry in walk(from) {
        let rel = entry.strip_prefix(from).unwrap();
        if rel.starts_with("sequences") {
            continue;
        }
        let dest = to.join(rel);
        std::fs::create_dir_all(dest.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &dest).unwrap();
    }
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files.extend(walk(&p));
        } else {
            files.push(p);
        }
    }
    files
}
