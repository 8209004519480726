//! Bad input on the command line and on disk: one line naming the file or value, exit 2.

use must_tests::*;

/// `must train` on `data` into `out` for two steps, with `extra` flags.
fn train_two_steps(
    data: &std::path::Path,
    out: &std::path::Path,
    extra: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "2",
    ];
    args.extend_from_slice(extra);
    must(&args)
}

fn eval_with_task(task: &std::path::Path, extra: &[&str]) -> std::process::Output {
    let out = tempfile::tempdir().unwrap();
    let mut args = vec![
        "eval",
        "--task",
        task.to_str().unwrap(),
        "--episodes-per-goal",
        "1",
        "--out",
    ];
    let out_s = out.path().join("r").to_str().unwrap().to_string();
    args.push(&out_s);
    args.extend_from_slice(extra);
    must(&args)
}

#[test]
fn a_missing_task_file_is_named() {
    let e = one_error(&eval_with_task(
        std::path::Path::new("tasks/nope.toml"),
        &[],
    ));
    assert!(e.contains("tasks/nope.toml"), "{e}");
}

#[test]
fn a_malformed_task_file_is_named() {
    let d = tempfile::tempdir().unwrap();
    let t = d.path().join("bad.toml");
    std::fs::write(&t, "name = [\n").unwrap();
    let e = one_error(&eval_with_task(&t, &[]));
    assert!(e.contains("bad.toml"), "{e}");
}

#[test]
fn an_unknown_field_or_skill_in_a_task_is_named() {
    let d = tempfile::tempdir().unwrap();
    let t = d.path().join("odd.toml");
    let base = std::fs::read_to_string(repo_root().join("tasks/pick-n-pack.toml")).unwrap();
    std::fs::write(&t, format!("{base}\ncolour = 'red'\n")).unwrap();
    let e = one_error(&eval_with_task(&t, &[]));
    assert!(e.contains("odd.toml") && e.contains("colour"), "{e}");
    std::fs::write(&t, base.replace("\"push\"", "\"juggle\"")).unwrap();
    let e = one_error(&eval_with_task(&t, &[]));
    assert!(e.contains("odd.toml") && e.contains("juggle"), "{e}");
}

#[test]
fn an_unknown_object_is_named() {
    let e = one_error(&eval_with_task(
        &repo_root().join("tasks/pick-n-pack.toml"),
        &["--objects", "long-box,teapot"],
    ));
    assert!(e.contains("teapot") && e.contains("long-box"), "{e}");
}

#[test]
fn bad_closed_loop_settings_are_named() {
    let task = repo_root().join("tasks/pick-n-pack.toml");
    let model = repo_root().join("models/default");
    let model = model.to_str().unwrap();
    for (flag, value) in [
        ("--hysteresis", "1.5"),
        ("--infer-every", "0"),
        ("--ensemble", "-1"),
        ("--threshold", "flip=1.5"),
        ("--threshold", "grasp=0.9"),
        ("--threshold", "flip"),
        ("--threshold", "flip=high"),
        ("--rewind-after", "-5"),
        ("--rewind-after", "soon"),
        ("--redo-after", "0"),
        ("--redo-after", "often"),
    ] {
        let setting = format!("{flag}={value}");
        let e = one_error(&eval_with_task(
            &task,
            &["--policy", "model", "--model", model, &setting],
        ));
        assert!(e.contains(flag), "{flag} {value}: {e}");
    }
}

#[test]
fn a_closed_loop_flag_given_to_the_experts_is_refused() {
    let task = repo_root().join("tasks/pick-n-pack.toml");
    for flag in ["--rewind-after", "--redo-after"] {
        let e = one_error(&eval_with_task(&task, &["--policy", "expert", flag, "5"]));
        assert!(e.contains(flag) && e.contains("--policy expert"), "{e}");
    }
    // The server's ProGSS chooses for a remote policy.
    let e = one_error(&eval_with_task(
        &task,
        &[
            "--policy",
            "remote",
            "--server",
            "127.0.0.1:9",
            "--redo-after",
            "5",
        ],
    ));
    assert!(
        e.contains("--redo-after") && e.contains("must serve"),
        "{e}"
    );
}

#[test]
fn segment_bounds_that_do_not_fit_the_plugin_are_named() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("model");
    let shipped = repo_root().join("models/base");
    std::fs::create_dir_all(model.join("heads")).unwrap();
    for f in ["model.toml", "backbone.safetensors", "progress.safetensors"] {
        std::fs::copy(shipped.join(f), model.join(f)).unwrap();
    }
    for e in std::fs::read_dir(shipped.join("heads")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), model.join("heads").join(e.file_name())).unwrap();
    }
    // Push has two segments; three bounds cannot be its.
    let mut file = backbone::checkpoint::read_model_file(&model).unwrap();
    file.segment_bounds
        .insert("push".into(), vec![0.5, 0.7, 1.0]);
    std::fs::write(model.join("model.toml"), toml::to_string(&file).unwrap()).unwrap();
    let task = repo_root().join("tasks/pick-n-pack.toml");
    let e = one_error(&eval_with_task(
        &task,
        &["--policy", "model", "--model", model.to_str().unwrap()],
    ));
    assert!(
        e.contains("segment_bounds.push") && e.contains("2 segments") && e.contains("model.toml"),
        "{e}"
    );
}

#[test]
fn a_head_trained_on_another_version_of_its_skill_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("model");
    copy_tree(&repo_root().join("models/base"), &model);
    let mut file = backbone::checkpoint::read_model_file(&model).unwrap();
    file.heads.get_mut("pick").unwrap().skill_version = "0.0.1".into();
    std::fs::write(model.join("model.toml"), toml::to_string(&file).unwrap()).unwrap();
    let task = repo_root().join("tasks/pick-n-pack.toml");
    let e = one_error(&eval_with_task(
        &task,
        &["--policy", "model", "--model", model.to_str().unwrap()],
    ));
    assert!(
        e.contains("`pick`")
            && e.contains("version 0.0.1")
            && e.contains("must finetune --skill pick"),
        "{e}"
    );
}

#[test]
fn an_unknown_flag_is_a_usage_error() {
    let o = must(&["eval", "--frobnicate"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn every_command_has_help() {
    for cmd in [
        "skills",
        "collect",
        "train",
        "eval",
        "expand",
        "finetune",
        "regress",
        "compare",
        "merge",
        "new-skill",
        "inspect",
        "bench-model",
        "bench",
        "serve",
        "bench-serve",
    ] {
        let o = must(&[cmd, "--help"]);
        assert!(o.status.success(), "{cmd} --help");
        assert!(stdout(&o).contains("Usage"), "{cmd}");
    }
}

#[test]
fn train_never_replaces_a_model_nor_walks_into_an_old_runs_checkpoints() {
    let d = tempfile::tempdir().unwrap();
    let data = collect_dataset(d.path(), "1", "3");
    let out = d.path().join("m");
    std::fs::create_dir(&out).unwrap();
    let train = |out: &std::path::Path| {
        must(&[
            "train",
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            "2",
            "--batch-size",
            "4",
        ])
    };
    let e = one_error(&train(&out));
    assert!(
        e.contains(out.to_str().unwrap()) && e.contains("already exists"),
        "{e}"
    );
    let fresh = d.path().join("n");
    std::fs::create_dir(d.path().join("n.ckpt")).unwrap();
    let e = one_error(&train(&fresh));
    assert!(e.contains("n.ckpt") && e.contains("--resume"), "{e}");
    assert!(!fresh.exists());
    // A finished model is never retrained by --resume either.
    std::fs::remove_dir(d.path().join("n.ckpt")).unwrap();
    assert!(train(&fresh).status.success());
    let before = std::fs::read(fresh.join("model.toml")).unwrap();
    let mut resumed: Vec<&str> = vec!["train", "--data", data.to_str().unwrap(), "--out"];
    resumed.extend([
        fresh.to_str().unwrap(),
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--resume",
    ]);
    let e = one_error(&must(&resumed));
    assert!(
        e.contains(fresh.to_str().unwrap()) && e.contains("finished"),
        "{e}"
    );
    assert_eq!(std::fs::read(fresh.join("model.toml")).unwrap(), before);
}

/// Rewrite one tensor of a dataset's first episode with Python (keeping its metadata).
fn corrupt_first_episode(data: &std::path::Path, edit: &str) {
    let python = std::env::var("MUST_PYTHON").expect("MUST_PYTHON is set by scripts/test.sh");
    let file = data.join("episodes/000000.safetensors");
    let script = format!(
        "from safetensors import safe_open\nfrom safetensors.numpy import save_file\nimport numpy as np\n\
         p = '{}'\nwith safe_open(p, 'np') as f:\n    meta = f.metadata()\n    t = {{k: f.get_tensor(k) for k in f.keys()}}\n\
         {edit}\nsave_file(t, p, metadata=meta)\n",
        file.display()
    );
    let o = std::process::Command::new(python)
        .arg("-c")
        .arg(&script)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_dataset_with_a_bad_skill_index_or_a_nan_is_refused_naming_the_episode() {
    for (edit, says) in [
        ("t['skill'][0] = 9", "names skill 9"),
        ("t['proprio'][0, 0] = np.nan", "non-finite"),
    ] {
        let d = tempfile::tempdir().unwrap();
        let data = collect_dataset(d.path(), "1", "5");
        corrupt_first_episode(&data, edit);
        let o = train_two_steps(&data, &d.path().join("m"), &[]);
        let e = one_error(&o);
        assert!(
            e.contains("000000.safetensors") && e.contains(says),
            "{edit}: {e}"
        );
    }
}

#[test]
fn a_goal_image_for_a_model_without_its_path_is_refused_naming_the_model() {
    let task = repo_root().join("tasks/pick-n-pack.toml");
    // The shipped models have the path: a model trained on instructions alone has not.
    let d = tempfile::tempdir().unwrap();
    let data = collect_dataset(d.path(), "1", "2");
    let model = d.path().join("instruction-only");
    let model_s = model.to_str().unwrap();
    let trained = train_two_steps(&data, &model, &["--goal-image-rate", "0"]);
    assert!(trained.status.success(), "{}", stderr(&trained));
    let o = eval_with_task(
        &task,
        &[
            "--policy",
            "model",
            "--model",
            model_s,
            "--goal-mode",
            "image",
        ],
    );
    let e = one_error(&o);
    assert!(e.contains(model_s) && e.contains("goal-image"), "{e}");
    let o = eval_with_task(&task, &["--goal-mode", "image"]);
    assert!(one_error(&o).contains("--goal-mode"));
}

#[test]
fn regress_against_a_model_of_another_backbone_or_skills_is_refused() {
    let model = repo_root().join("models/default");
    for (against, says) in [
        ("models/single-head", "single-head"),
        ("models/base", "no head"),
    ] {
        let o = must(&[
            "regress",
            "--model",
            model.to_str().unwrap(),
            "--against",
            repo_root().join(against).to_str().unwrap(),
            "--skill",
            "center",
            "--episodes",
            "1",
        ]);
        let e = one_error(&o);
        assert!(e.contains(against) && e.contains(says), "{e}");
    }
    let o = must(&[
        "regress",
        "--model",
        model.to_str().unwrap(),
        "--starts",
        "/nonexistent/handovers.jsonl",
    ]);
    assert!(one_error(&o).contains("/nonexistent/handovers.jsonl"));
}

#[test]
fn out_of_range_numbers_are_usage_errors_not_panics() {
    let task = repo_root().join("tasks/pick-n-pack.toml");
    for (flags, says) in [
        (&["--plugin-timeout", "1e20"][..], "--plugin-timeout"),
        (
            &["--plugin-memory", "99999999999999"][..],
            "--plugin-memory",
        ),
        (&["--episodes-per-goal", "0"][..], "--episodes-per-goal"),
    ] {
        let o = eval_with_task(&task, flags);
        let e = one_error(&o);
        assert!(e.contains(says), "{flags:?}: {e}");
    }
}

#[test]
fn a_manifest_with_a_zero_stride_or_another_image_shape_is_refused() {
    for (field, value, says) in [
        ("obs_stride", serde_json::json!(0), "obs_stride"),
        ("image_shape", serde_json::json!([2, 40, 60]), "image_shape"),
    ] {
        let d = tempfile::tempdir().unwrap();
        let data = collect_dataset(d.path(), "1", "5");
        let manifest = data.join("dataset.json");
        let mut json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
        json[field] = value;
        std::fs::write(&manifest, serde_json::to_string(&json).unwrap()).unwrap();
        let o = train_two_steps(&data, &d.path().join("m"), &[]);
        let e = one_error(&o);
        assert!(e.contains("dataset.json") && e.contains(says), "{e}");
    }
}

/// A model with an outside skill can be trained from scratch: the isolated plugin's zygote
/// starts before any thread (it was refused as "a bug in must").
#[test]
fn train_runs_with_an_outside_plugin_folder() {
    let d = tempfile::tempdir().unwrap();
    let data = collect_dataset(d.path(), "1", "5");
    let plugins = d.path().join("plugins");
    std::fs::create_dir_all(&plugins).unwrap();
    // The dataset's skills from a folder of their own: outside skills, isolated by default.
    for skill in ["flip", "pick", "pack", "push"] {
        let name = format!("must_skill_{skill}");
        must_tests::copy_lib(&name, &plugins, &format!("lib{name}.so"));
    }
    let o = train_two_steps(
        &data,
        &d.path().join("m"),
        &[
            "--no-default-plugins",
            "--plugins",
            plugins.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

/// `eval` (and `regress --out`) into the folder of an earlier run is refused, naming it,
/// and leaves that run as it was; `--resume` continues it.
#[test]
fn eval_never_writes_over_an_earlier_run() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("r");
    let out_s = out.to_str().unwrap();
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--task",
            "tasks/pick-n-pack.toml",
            "--episodes-per-goal",
            "1",
            "--out",
            out_s,
        ];
        args.extend_from_slice(extra);
        must(&args)
    };
    assert!(eval(&[]).status.success());
    let report = std::fs::read(out.join("report.json")).unwrap();
    let e = one_error(&eval(&["--seed", "5"]));
    assert!(e.contains(out_s) && e.contains("earlier run"), "{e}");
    assert_eq!(std::fs::read(out.join("report.json")).unwrap(), report);
    assert!(eval(&["--resume"]).status.success());
    let e = one_error(&must(&[
        "regress",
        "--model",
        "models/default",
        "--skill",
        "flip",
        "--episodes",
        "1",
        "--out",
        out_s,
    ]));
    assert!(e.contains("earlier run"), "{e}");
}
