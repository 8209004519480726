//! Training: a few steps on tiny data lower the loss; a killed run leaves its last complete
//! checkpoint loadable and `--resume` finishes it; bad datasets are refused.

use std::path::{Path, PathBuf};

use backbone::{ModelConfig, PolicyKind};
use must::dataset::Dataset;
use must::train::{Samples, TrainOptions, latest_checkpoint, load_samples, train};
use must_tests::*;

fn tiny_dataset(dir: &Path) -> PathBuf {
    collect_dataset(dir, "2", "21")
}

/// A tiny dataset in a temporary folder (kept while the folder lives), opened and loaded,
/// with libtorch on one thread.
fn tiny_samples() -> (tempfile::TempDir, Dataset, Samples) {
    tch::set_num_threads(1);
    let d = tempfile::tempdir().unwrap();
    let ds = Dataset::open(&tiny_dataset(d.path())).unwrap();
    let samples = load_samples(&ds, &ModelConfig::small()).unwrap();
    (d, ds, samples)
}

/// `must train` for one step of `ds` into `out`, with `extra` arguments.
fn train_one_step(ds: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        "--data",
        ds.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "1",
    ];
    args.extend_from_slice(extra);
    must(&args)
}

fn opts(policy: PolicyKind, out: PathBuf, steps: u64) -> TrainOptions {
    TrainOptions {
        policy,
        steps,
        batch_size: 16,
        learning_rate: 1e-3,
        seed: 3,
        checkpoint_every: 0,
        out,
        resume: false,
        skill_weights: Default::default(),
        ema: None,
        chunk_decay: None,
        mixed_batches: false,
        goal_image_rate: 0.5,
        device: tch::Device::Cpu,
        replicas: 1,
        dim: None,
        layers: None,
    }
}

#[test]
fn a_few_steps_lower_the_loss_for_both_policies() {
    let (d, ds, samples) = tiny_samples();
    // Push's two segments get rising bounds from the labels, the last one 1; ProGSS reads
    // the running segment off them.
    let push = &samples.segment_bounds["push"];
    assert!(
        push.len() == 2 && 0.0 < push[0] && push[0] < push[1] && push[1] == 1.0,
        "{push:?}"
    );
    assert_eq!(samples.segment_bounds.len(), 1, "only push has segments");
    // One model, and the batch cut into data-parallel shares (`must train --threads 2`).
    for (policy, mixed, replicas) in [
        (PolicyKind::Must, false, 1),
        (PolicyKind::Must, true, 1),
        (PolicyKind::SingleHead, false, 1),
        (PolicyKind::Must, false, 2),
        (PolicyKind::Must, true, 2),
        (PolicyKind::SingleHead, false, 2),
    ] {
        let o = TrainOptions {
            mixed_batches: mixed,
            device: tch::Device::Cpu,
            replicas,
            ..opts(policy, d.path().join("m"), 40)
        };
        let (_, losses) = train(&ds, &samples, &o, |_, _| {}).unwrap();
        let mean = |s: &[must::train::LossPoint]| {
            s.iter().map(|p| p.action + p.progress).sum::<f64>() / s.len() as f64
        };
        let (first, last) = (mean(&losses[..8]), mean(&losses[32..]));
        assert!(
            last < first * 0.9,
            "{} (mixed batches: {mixed}, {replicas} shares): loss {first:.3} → {last:.3}",
            policy.name()
        );
    }
}

#[test]
fn data_parallel_training_repeats_exactly_and_starts_where_one_model_does() {
    let (d, ds, samples) = tiny_samples();
    let run = |replicas| {
        let o = TrainOptions {
            replicas,
            ..opts(PolicyKind::Must, d.path().join("m"), 6)
        };
        let (model, losses) = train(&ds, &samples, &o, |_, _| {}).unwrap();
        (backbone::fingerprint(&model.backbone.vs), losses)
    };
    let (one, one_losses) = run(1);
    let (two, two_losses) = run(2);
    let (again, again_losses) = run(2);
    assert_eq!(two, again, "a seed and a share count fix the weights");
    let values = |l: &[must::train::LossPoint]| -> Vec<(f64, f64)> {
        l.iter().map(|p| (p.action, p.progress)).collect()
    };
    assert_eq!(values(&two_losses), values(&again_losses));
    // The first step's weights are the same, so its loss is, up to rounding; the shares'
    // gradients round differently, so the weights then part.
    let (a, b) = (one_losses[0], two_losses[0]);
    assert!(
        (a.action - b.action).abs() < 1e-5 && (a.progress - b.progress).abs() < 1e-5,
        "{a:?} against {b:?}"
    );
    assert_ne!(one, two);
}

#[test]
fn a_mixed_batch_updates_every_head_and_an_alternating_one_only_its_own() {
    let (d, ds, samples) = tiny_samples();
    let heads = |m: &backbone::Model| -> Vec<String> {
        m.heads
            .iter()
            .map(|(_, h)| backbone::fingerprint(&h.vs))
            .collect()
    };
    // The weights a run starts from: the seed fixes them.
    let o = opts(PolicyKind::Must, d.path().join("m"), 1);
    tch::manual_seed(o.seed as i64);
    let skills: Vec<String> = ds.manifest.skills.iter().map(|s| s.name.clone()).collect();
    let init = heads(&backbone::Model::new(
        ModelConfig::small(),
        PolicyKind::Must,
        skills,
        tch::Device::Cpu,
    ));
    for mixed in [false, true] {
        let o = TrainOptions {
            mixed_batches: mixed,
            device: tch::Device::Cpu,
            ..o.clone()
        };
        let (model, _) = train(&ds, &samples, &o, |_, _| {}).unwrap();
        let changed = heads(&model)
            .iter()
            .zip(&init)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(changed, if mixed { 4 } else { 1 }, "mixed batches: {mixed}");
    }
}

/// The bytes of every `.safetensors` file under `dir`, by path within it.
fn weight_files(dir: &std::path::Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    must_tests::files_under(dir, |p| p.extension().is_some_and(|x| x == "safetensors"))
}

#[test]
fn a_killed_run_keeps_its_last_checkpoint_and_resumes() {
    let d = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(d.path());
    let out = d.path().join("model");
    let args = |resume: bool| {
        let mut a = vec![
            "train".to_string(),
            "--data".into(),
            ds.to_str().unwrap().into(),
            "--out".into(),
            out.to_str().unwrap().into(),
            "--steps".into(),
            "60".into(),
            "--batch-size".into(),
            "8".into(),
            "--checkpoint-every".into(),
            "3".into(),
            // With a weight average, whose checkpoints carry it beside the raw weights.
            "--ema".into(),
            "0.99".into(),
        ];
        if resume {
            a.push("--resume".into());
        }
        a
    };
    // Killed after step 10 (the trainer's fault injection, so that the kill is not a race
    // against a fast machine): checkpoints of steps 3, 6 and 9 were written.
    let killed = std::process::Command::new(must_bin())
        .args(args(false))
        .current_dir(repo_root())
        .env("MUST_FAULT_ABORT_AFTER_STEP", "10")
        .output()
        .unwrap();
    assert!(!killed.status.success(), "the injected abort ends the run");
    let last = latest_checkpoint(&out).expect("a complete checkpoint survives the kill");
    let (_, file) = backbone::load(&last, tch::Device::Cpu).expect("the last checkpoint loads");
    assert_eq!(file.training.step, 9);
    assert!(
        !out.join("model.toml").exists(),
        "no final model from a killed run"
    );

    let o = must(&args(true).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("resuming from"), "{}", stderr(&o));
    // Its summary gives the whole run's steps and says which of them this run took (its
    // time and speed are of those alone).
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(
        said.contains("for 60 steps (the last 51 of them in this run, "),
        "{said}"
    );
    // The loss history is the whole run's: every step, the first nine as the killed run
    // logged them (the same seed and data give the same first steps as a run not killed).
    let losses = must::train::read_loss_csv(&out).unwrap();
    let steps: Vec<u64> = losses.iter().map(|p| p.step).collect();
    assert_eq!(steps, (0..60).collect::<Vec<_>>());
    let whole = d.path().join("whole");
    let mut uninterrupted = args(false);
    let at = uninterrupted
        .iter()
        .position(|a| *a == out.to_str().unwrap())
        .unwrap();
    uninterrupted[at] = whole.to_str().unwrap().into();
    let o = must(&uninterrupted.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!String::from_utf8_lossy(&o.stdout).contains("in this run"));
    // The resumed run is the uninterrupted one bit for bit (Adam's moments were saved with
    // the checkpoint): its loss history, its weight average and its last raw weights.
    let whole_losses = must::train::read_loss_csv(&whole).unwrap();
    assert_eq!(losses, whole_losses);
    for (a, b) in [
        (out.clone(), whole.clone()),
        (
            must::train::checkpoint_root(&out).join("step-0000060"),
            must::train::checkpoint_root(&whole).join("step-0000060"),
        ),
    ] {
        let weights = weight_files(&a);
        assert!(weights.len() >= 3, "{weights:?}");
        assert_eq!(
            weights,
            weight_files(&b),
            "{} and {}",
            a.display(),
            b.display()
        );
    }
    // A checkpoint from before checkpoints kept their history and Adam's moments still
    // resumes.
    let old = d.path().join("old");
    let mut killed_old = args(false);
    let at = killed_old
        .iter()
        .position(|a| *a == out.to_str().unwrap())
        .unwrap();
    killed_old[at] = old.to_str().unwrap().into();
    let o = std::process::Command::new(must_bin())
        .args(&killed_old)
        .current_dir(repo_root())
        .env("MUST_FAULT_ABORT_AFTER_STEP", "10")
        .output()
        .unwrap();
    assert!(!o.status.success());
    for e in std::fs::read_dir(must::train::checkpoint_root(&old)).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.ends_with(".csv") || name.starts_with("adam-") {
            std::fs::remove_file(p).unwrap();
        }
    }
    let mut resumed_old = killed_old.clone();
    resumed_old.push("--resume".into());
    let o = must(&resumed_old.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("no loss history"), "{}", stderr(&o));
    assert!(stderr(&o).contains("no optimiser state"), "{}", stderr(&o));
    let steps: Vec<u64> = must::train::read_loss_csv(&old)
        .unwrap()
        .iter()
        .map(|p| p.step)
        .collect();
    assert_eq!(steps, (9..60).collect::<Vec<_>>());
    let (shipped, done) = backbone::load(&out, tch::Device::Cpu).unwrap();
    assert_eq!(done.training.step, 60);
    assert_eq!(done.training.ema, Some(0.99));
    // The output is the average; the last raw weights stay beside it, and differ.
    let raw_dir = must::train::checkpoint_root(&out).join("step-0000060");
    let (raw, raw_file) = backbone::load(&raw_dir, tch::Device::Cpu).unwrap();
    assert!(
        raw_dir
            .join(must::train::EMA_DIR)
            .join("model.toml")
            .exists()
    );
    assert_ne!(raw_file.backbone_fingerprint, done.backbone_fingerprint);
    let obs = backbone::Observation::synthetic(&shipped.config, 1);
    let (a, b) = tch::no_grad(|| (shipped.forward_all(&obs), raw.forward_all(&obs)));
    assert!(!a.chunks[0].allclose(&b.chunks[0], 1e-6, 1e-6, false));
}

#[test]
fn resume_refuses_the_checkpoints_of_another_run() {
    let d = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(d.path());
    let out = d.path().join("model");
    let run = |steps: &str, resume: bool, abort: Option<&str>| {
        let mut cmd = std::process::Command::new(must_bin());
        cmd.args([
            "train",
            "--data",
            ds.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            steps,
            "--batch-size",
            "8",
            "--checkpoint-every",
            "2",
        ])
        .current_dir(repo_root());
        if resume {
            cmd.arg("--resume");
        }
        if let Some(n) = abort {
            cmd.env("MUST_FAULT_ABORT_AFTER_STEP", n);
        }
        cmd.output().unwrap()
    };
    // A longer run, killed at step 4, leaves its checkpoints; a shorter one must not resume
    // them as its own.
    assert!(!run("50", false, Some("4")).status.success());
    let o = run("20", true, None);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = &error_lines(&o)[0];
    assert!(
        e.contains("another steps (50)") && e.contains(".ckpt"),
        "{e}"
    );
    assert!(!out.join("model.toml").exists());
    // With its own options it resumes.
    let o = run("50", true, None);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("(step 4)"), "{}", stderr(&o));
}

#[test]
fn bad_training_settings_are_named() {
    let d = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(d.path());
    for (flag, value) in [
        ("--ema", "1"),
        ("--chunk-decay", "-1"),
        ("--chunk-decay", "NaN"),
    ] {
        let setting = format!("{flag}={value}");
        let o = train_one_step(&ds, &d.path().join("m"), &[&setting]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}");
        assert!(
            error_lines(&o)[0].contains(flag),
            "{flag} {value}: {:?}",
            error_lines(&o)
        );
    }
}

#[test]
fn training_refuses_bad_datasets() {
    let d = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(d.path());
    let m = ds.join("dataset.json");
    let manifest = std::fs::read_to_string(&m).unwrap();
    let mut empty: serde_json::Value = serde_json::from_str(&manifest).unwrap();
    empty["episodes"] = serde_json::json!([]);
    std::fs::write(&m, empty.to_string()).unwrap();
    let out = d.path().join("x");
    let train = || train_one_step(&ds, &out, &[]);
    let o = train();
    assert_eq!(o.status.code(), Some(2));
    assert!(
        error_lines(&o)[0].contains("no episodes")
            && error_lines(&o)[0].contains(ds.to_str().unwrap())
    );
    std::fs::write(
        &m,
        manifest.replace(&format!("\"{}\"", env!("CARGO_PKG_VERSION")), "\"0.0.9\""),
    )
    .unwrap();
    let o = train();
    assert_eq!(o.status.code(), Some(2));
    assert!(
        error_lines(&o)[0].contains("0.0.9"),
        "{:?}",
        error_lines(&o)
    );
}

#[test]
fn training_refuses_a_bad_skill_weight() {
    let d = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(d.path());
    let out = d.path().join("x");
    for (value, says) in [("nosuch=2", "no skill `nosuch`"), ("push=0", "SKILL=W")] {
        let o = train_one_step(&ds, &out, &["--skill-weight", value]);
        assert_eq!(o.status.code(), Some(2));
        let lines = error_lines(&o);
        assert!(
            lines.len() == 1 && lines[0].contains(value) && lines[0].contains(says),
            "{lines:?}"
        );
        assert!(!out.exists(), "nothing is written for a refused run");
    }
}

#[test]
fn training_refuses_a_backbone_size_it_cannot_build() {
    let d = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(d.path());
    let out = d.path().join("x");
    for (flag, value, says) in [
        ("--dim", "30", "multiple of the 4 attention heads"),
        ("--layers", "0", "from 1 to 32"),
    ] {
        let o = train_one_step(&ds, &out, &[flag, value]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}");
        let lines = error_lines(&o);
        assert!(
            lines.len() == 1
                && lines[0].contains(flag)
                && lines[0].contains(value)
                && lines[0].contains(says),
            "{lines:?}"
        );
        assert!(!out.exists(), "nothing is written for a refused run");
    }
}

#[test]
fn single_head_refuses_the_flags_that_share_batches_between_heads() {
    let d = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(d.path());
    let out = d.path().join("sh");
    for extra in [&["--mixed-batches"][..], &["--skill-weight", "push=2"][..]] {
        let mut args = vec!["--policy", "single-head"];
        args.extend_from_slice(extra);
        let o = train_one_step(&ds, &out, &args);
        assert_eq!(o.status.code(), Some(2), "{extra:?}");
        let lines = error_lines(&o);
        assert!(
            lines.len() == 1 && lines[0].contains(extra[0]) && lines[0].contains("single-head"),
            "{lines:?}"
        );
        assert!(!out.exists(), "nothing is written for a refused run");
    }
}
