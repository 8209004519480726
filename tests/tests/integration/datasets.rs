//! Datasets: collected from the experts, readable, and refused when truncated or foreign.

use must_tests::*;

#[test]
fn collect_writes_a_checked_dataset_with_progress_labels() {
    let d = tempfile::tempdir().unwrap();
    let ds = collect_dataset(d.path(), "2", "5");
    let data = must::dataset::Dataset::open(&ds).unwrap();
    assert_eq!(data.manifest.episodes.len(), 2);
    assert_eq!(
        data.manifest
            .skills
            .iter()
            .map(|s| s.name.as_str())
            .collect::<Vec<_>>(),
        ["flip", "pick", "pack", "push"]
    );
    let ep = data.episode(0).unwrap();
    let t = ep.actions.len();
    assert!(t > 100);
    // Labels start at or below α and end at 1 for every skill of the sequence.
    assert!(
        ep.progress[0].iter().skip(1).all(|&r| r == 0.0),
        "later skills start at 0"
    );
    assert!(
        ep.progress[t - 1].iter().all(|&r| (r - 1.0).abs() < 1e-6),
        "all done at the end"
    );
    // Each skill's label never decreases.
    for i in 0..4 {
        assert!(
            ep.progress.windows(2).all(|w| w[1][i] >= w[0][i] - 1e-6),
            "skill {i} is monotone"
        );
    }
    // The acting skill walks the sequence in order.
    assert!(ep.skill.windows(2).all(|w| w[1] >= w[0]));
    // Suction is recorded as a level, and the default collection is the shipped data's
    // recipe (DART-style perturbed).
    assert!(ep.actions.iter().all(|a| a[6] == 1.0 || a[6] == -1.0));
    assert!(ep.actions.iter().any(|a| a[6] == 1.0));
    assert_eq!(data.manifest.perturbation.rate, 0.6);
    assert_eq!(
        ep.metadata["instruction"],
        must::dataset::instruction(skill_api::Corner::TopLeft)
    );
    let o = must(&["inspect", ds.to_str().unwrap()]);
    assert!(
        o.status.success() && stdout(&o).contains("episodes 2"),
        "{}",
        stdout(&o)
    );
}

#[test]
fn perturbed_steps_are_flagged_and_never_trained_on() {
    let d = tempfile::tempdir().unwrap();
    let ds = d.path().join("ds");
    let o = must(&[
        "collect",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--perturb",
        "1.5",
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let data = must::dataset::Dataset::open(&ds).unwrap();
    assert_eq!(data.manifest.perturbation.rate, 1.5);
    let cfg = backbone::ModelConfig::small();
    let samples = must::train::load_samples(&data, &cfg).unwrap();
    let stride = data.manifest.obs_stride as usize;
    let (mut frames, mut clean) = (0, 0);
    for i in 0..data.manifest.episodes.len() {
        let ep = data.episode(i).unwrap();
        let t = ep.actions.len();
        assert!(ep.perturbed.iter().any(|&p| p), "episode {i} was perturbed");
        for step in (0..t).step_by(stride) {
            frames += 1;
            let h = (step + cfg.chunk_len as usize).min(t);
            clean += ep.perturbed[step..h].iter().all(|&p| !p) as usize;
        }
    }
    assert!(clean < frames);
    assert_eq!(samples.len(), clean);
}

#[test]
fn collection_is_deterministic_for_a_seed() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (da, db) = (
        collect_dataset(a.path(), "2", "9"),
        collect_dataset(b.path(), "2", "9"),
    );
    let same = std::fs::read(da.join("dataset.json")).unwrap()
        == std::fs::read(db.join("dataset.json")).unwrap();
    assert!(same, "the manifests differ");
    for i in 0..2 {
        // Byte for byte, the header's metadata included (its keys are written sorted).
        let file = format!("episodes/{i:06}.safetensors");
        assert!(
            std::fs::read(da.join(&file)).unwrap() == std::fs::read(db.join(&file)).unwrap(),
            "{file} differs"
        );
    }
    let (da, db) = (
        must::dataset::Dataset::open(&da).unwrap(),
        must::dataset::Dataset::open(&db).unwrap(),
    );
    for i in 0..2 {
        let (ea, eb) = (da.episode(i).unwrap(), db.episode(i).unwrap());
        assert!(
            ea.actions == eb.actions && ea.proprio == eb.proprio,
            "episode {i}: trajectories differ"
        );
        assert!(
            ea.progress == eb.progress && ea.pick_images == eb.pick_images,
            "episode {i}: labels or images differ"
        );
        assert_eq!(ea.metadata, eb.metadata);
    }
}

#[test]
fn a_truncated_episode_is_refused_with_its_path() {
    let d = tempfile::tempdir().unwrap();
    let ds = collect_dataset(d.path(), "1", "3");
    let ep = ds.join("episodes/000000.safetensors");
    let bytes = std::fs::read(&ep).unwrap();
    std::fs::write(&ep, &bytes[..bytes.len() / 2]).unwrap();
    let o = must(&["inspect", ds.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let errs = error_lines(&o);
    assert_eq!(errs.len(), 1);
    assert!(
        errs[0].contains("000000.safetensors") && errs[0].contains("truncated"),
        "{errs:?}"
    );
}

#[test]
fn a_dataset_without_manifest_or_missing_episode_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let ds = collect_dataset(d.path(), "1", "4");
    std::fs::remove_file(ds.join("episodes/000000.safetensors")).unwrap();
    let err = must::dataset::Dataset::open(&ds).unwrap_err().to_string();
    assert!(
        err.contains("truncated dataset") && err.contains(ds.to_str().unwrap()),
        "{err}"
    );
    std::fs::remove_file(ds.join("dataset.json")).unwrap();
    let err = must::dataset::Dataset::open(&ds).unwrap_err().to_string();
    assert!(
        err.contains("dataset.json") && err.contains(ds.to_str().unwrap()),
        "{err}"
    );
}

#[test]
fn a_dataset_from_another_cell_version_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let ds = collect_dataset(d.path(), "1", "6");
    let m = ds.join("dataset.json");
    let text = std::fs::read_to_string(&m)
        .unwrap()
        .replace(must::cell::CELL_VERSION, "must-cell/0");
    std::fs::write(&m, text).unwrap();
    let o = must(&["inspect", ds.to_str().unwrap()]);
    let errs = error_lines(&o);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        errs[0].contains("must-cell/0") && errs[0].contains(ds.to_str().unwrap()),
        "{errs:?}"
    );
}

#[test]
fn a_dataset_is_refused_when_its_skills_differ() {
    let d = tempfile::tempdir().unwrap();
    let ds = must::dataset::Dataset::open(&collect_dataset(d.path(), "1", "7")).unwrap();
    let mut skills: Vec<(String, String)> = ds
        .manifest
        .skills
        .iter()
        .map(|s| (s.name.clone(), s.version.clone()))
        .collect();
    assert!(ds.check_skills(&skills).is_ok());
    skills[1].1 = "9.9.9".into();
    let err = ds.check_skills(&skills).unwrap_err().to_string();
    assert!(err.contains("pick 9.9.9"), "{err}");
}

#[test]
fn collect_refuses_to_overwrite() {
    let d = tempfile::tempdir().unwrap();
    let ds = collect_dataset(d.path(), "1", "8");
    let o = must(&[
        "collect",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes",
        "1",
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(error_lines(&o)[0].contains("already exists"));
}

#[test]
fn python_reads_an_episode_with_safetensors() {
    let Ok(python) = std::env::var("MUST_PYTHON") else {
        panic!("MUST_PYTHON is not set: run the tests through scripts/test.sh");
    };
    let d = tempfile::tempdir().unwrap();
    let ds = collect_dataset(d.path(), "1", "2");
    let script = "import sys, json\nfrom safetensors.numpy import load_file\n\
        m = json.load(open(sys.argv[1] + '/dataset.json'))\n\
        e = load_file(sys.argv[1] + '/' + m['episodes'][0]['file'])\n\
        assert e['progress'].shape[1] == len(m['skills'])\n\
        assert e['pick_images'].shape[1:] == (2, 48, 60)\n\
        print(e['actions'].shape[0])\n";
    let o = std::process::Command::new(python)
        .args(["-c", script, ds.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let steps: usize = String::from_utf8_lossy(&o.stdout).trim().parse().unwrap();
    assert_eq!(
        steps,
        must::dataset::Dataset::open(&ds).unwrap().manifest.episodes[0].steps
    );
}

#[test]
fn world_change_redos_restart_push_from_a_near_miss() {
    let d = tempfile::tempdir().unwrap();
    let ds = d.path().join("ds");
    let o = must(&[
        "collect",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes",
        "3",
        "--seed",
        "5",
        "--redo",
        "1",
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("redos"), "{}", stdout(&o));
    let data = must::dataset::Dataset::open(&ds).unwrap();
    let entries = &data.manifest.episodes;
    let redos: Vec<usize> = (0..entries.len()).filter(|&i| entries[i].redo).collect();
    assert!(!redos.is_empty(), "a chance of 1 draws a redo");
    for &i in &redos {
        // A redo follows the episode it redoes, from the same seed.
        assert!(i > 0 && !entries[i - 1].redo && entries[i - 1].seed == entries[i].seed);
        let ep = data.episode(i).unwrap();
        let t = ep.actions.len();
        assert_eq!(ep.metadata["redo"], "true");
        assert!(ep.skill.iter().all(|&s| s == 3), "only push acts in a redo");
        for row in &ep.progress {
            assert!(
                row[..3].iter().all(|&r| r == 1.0),
                "earlier skills stay done"
            );
        }
        assert!(ep.progress[0][3] < 0.97, "the knock undid push");
        assert!((ep.progress[t - 1][3] - 1.0).abs() < 1e-6);
        assert!(ep.progress.windows(2).all(|w| w[1][3] >= w[0][3] - 1e-6));
        // Cameras every stride steps counted from the redo's own first step.
        let stride = data.manifest.obs_stride as usize;
        assert_eq!(
            ep.pick_images.len(),
            t.div_ceil(stride) * must::cell::Image::LEN
        );
    }
    let bad = must(&[
        "collect",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes",
        "1",
        "--redo",
        "1.5",
        "--out",
        d.path().join("bad").to_str().unwrap(),
    ]);
    assert!(!bad.status.success() && stderr(&bad).contains("--redo"));
}
