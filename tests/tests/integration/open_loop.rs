//! `must open-loop` and `eval --control open-loop`: the heads are retrained to give whole
//! skills with the backbone and progress head untouched, the loss falls, the episode looks
//! once a trajectory, and mismatched models and flags are refused in one line.

use std::path::{Path, PathBuf};

use must_tests::*;
use tch::Tensor;

/// A part's tensors by name (a file's order is not its content).
fn tensors(file: &Path) -> Vec<(String, Tensor)> {
    let mut t = Tensor::read_safetensors(file).unwrap();
    t.sort_by(|a, b| a.0.cmp(&b.0));
    t
}

fn same_file_tensors(a: &Path, b: &Path) -> bool {
    let (a, b) = (tensors(a), tensors(b));
    a.len() == b.len()
        && a.iter()
            .zip(&b)
            .all(|((n, x), (m, y))| n == m && x.size() == y.size() && x.equal(y))
}

/// `models/base` made open loop on a few episodes and steps, into `dir/open-loop`.
fn small_open_loop(dir: &Path) -> PathBuf {
    let data = collect_dataset(dir, "4", "5");
    let out = dir.join("open-loop");
    let o = must(&[
        "open-loop",
        "--model",
        "models/base",
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "120",
        "--seed",
        "2",
    ]);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    out
}

/// `must eval` of pick-n-pack under `model` into `out`, with `extra` flags.
fn eval(model: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "eval",
        "--task",
        "tasks/pick-n-pack.toml",
        "--policy",
        "model",
        "--model",
        model,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    must(&args)
}

#[test]
fn open_loop_retrains_every_head_lowers_its_loss_and_keeps_the_backbone_and_progress() {
    let dir = tempfile::tempdir().unwrap();
    let out = small_open_loop(dir.path());
    let base = repo_root().join("models/base");
    for part in ["backbone.safetensors", "progress.safetensors"] {
        assert!(
            same_file_tensors(&base.join(part), &out.join(part)),
            "{part} changed"
        );
    }
    for skill in ["flip", "pick", "pack", "push"] {
        let file = format!("heads/{skill}.safetensors");
        assert!(
            !same_file_tensors(&base.join(&file), &out.join(&file)),
            "the {skill} head was not retrained"
        );
    }
    let toml: toml::Table = std::fs::read_to_string(out.join("model.toml"))
        .unwrap()
        .parse()
        .unwrap();
    assert!(toml["open_loop"]["waypoint_hold"].as_integer().unwrap() > 0);
    assert_eq!(
        toml["heads"]["pick"]["origin"]["made"].as_str(),
        Some("open-loop")
    );
    // Each head's 120 steps follow one another in loss.csv: the first head's loss falls.
    let csv = std::fs::read_to_string(out.join("loss.csv")).unwrap();
    let action: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    assert_eq!(action.len(), 4 * 120);
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    assert!(
        mean(&action[100..120]) < mean(&action[..20]),
        "flip's loss did not fall: {:?}",
        &action[..120]
    );
}

#[test]
fn an_open_loop_model_looks_once_a_trajectory_and_refuses_what_does_not_fit() {
    let dir = tempfile::tempdir().unwrap();
    let model = small_open_loop(dir.path());
    let model_s = model.to_str().unwrap();
    let report = dir.path().join("eval");
    let o = eval(
        model_s,
        &report,
        &["--episodes-per-goal", "1", "--videos", "0", "--plots", "0"],
    );
    assert!(
        o.status.success() || o.status.code() == Some(1),
        "{}",
        stderr(&o)
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("report.json")).unwrap())
            .unwrap();
    assert!(json["closed_loop"]["open_loop"].as_u64().unwrap() > 0);
    for e in json["episode_results"].as_array().unwrap() {
        let steps: Vec<u64> = e["inferences"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| i["step"].as_u64().unwrap())
            .collect();
        // The first trajectory is the first skill's 50 waypoints, a step each at least.
        if let [first, second, ..] = steps[..] {
            assert!(
                second - first >= 50,
                "looked again after {} steps",
                second - first
            );
        }
    }

    let refused = |model: &str, control: &str| {
        let out = dir.path().join(format!("refused-{control}"));
        eval(model, &out, &["--control", control])
    };
    let e = one_error(&refused("models/base", "open-loop"));
    assert!(
        e.contains("models/base") && e.contains("must open-loop"),
        "{e}"
    );
    let e = one_error(&refused(model_s, "closed-loop"));
    assert!(e.contains("closed-loop") && e.contains(model_s), "{e}");
    let again = dir.path().join("again");
    let e = one_error(&must(&[
        "open-loop",
        "--model",
        model_s,
        "--data",
        "data-unused",
        "--out",
        again.to_str().unwrap(),
    ]));
    assert!(e.contains("already gives whole skills"), "{e}");
    assert!(!again.exists());
    let socket = format!("unix:{}", dir.path().join("s.sock").display());
    let e = one_error(&must(&["serve", "--model", model_s, "--listen", &socket]));
    assert!(e.contains("must serve"), "{e}");
}
