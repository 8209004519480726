//! What the expansion and finetune tests read of a model folder: its tensors by part, its
//! `model.toml`, its loss curve, and `must` run to succeed or to be refused.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use must_tests::*;
use tch::Tensor;

/// Every tensor of every part of a model folder, by `part:name`.
pub(super) fn tensors(dir: &Path) -> BTreeMap<String, Tensor> {
    let mut files = vec![
        dir.join("backbone.safetensors"),
        dir.join("progress.safetensors"),
    ];
    for sub in ["heads", "progress"] {
        if let Ok(entries) = std::fs::read_dir(dir.join(sub)) {
            files.extend(entries.map(|e| e.unwrap().path()));
        }
    }
    let mut out = BTreeMap::new();
    for f in files.into_iter().filter(|f| f.exists()) {
        let part = f.strip_prefix(dir).unwrap().display().to_string();
        for (name, t) in Tensor::read_safetensors(&f).unwrap() {
            out.insert(format!("{part}:{name}"), t);
        }
    }
    out
}

pub(super) fn same(a: &Tensor, b: &Tensor) -> bool {
    a.size() == b.size() && a.equal(b)
}

/// Run `must` and insist it succeeded.
pub(super) fn ok(args: &[&str]) -> std::process::Output {
    let o = must(args);
    assert!(
        o.status.success(),
        "must {args:?}\n{}{}",
        stdout(&o),
        stderr(&o)
    );
    o
}

/// Mean action loss of the first and last `n` logged steps of a run's `loss.csv`.
pub(super) fn first_and_last_loss(dir: &Path, n: usize) -> (f64, f64) {
    first_and_last(dir, 1, n)
}

/// Mean of `loss.csv`'s `column` (1: action, 2: progress) over its first and last `n` rows.
pub(super) fn first_and_last(dir: &Path, column: usize, n: usize) -> (f64, f64) {
    let csv = std::fs::read_to_string(dir.join("loss.csv")).unwrap();
    let values: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(column).unwrap().parse().unwrap())
        .collect();
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    (mean(&values[..n]), mean(&values[values.len() - n..]))
}

pub(super) fn model_toml(dir: &Path) -> toml::Table {
    std::fs::read_to_string(dir.join("model.toml"))
        .unwrap()
        .parse()
        .unwrap()
}

pub(super) fn file_bytes(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    must_tests::files_under(dir, |_| true)
}

/// The one error line of a refused run, after checking its exit status is 2.
pub(super) fn refused(args: &[&str]) -> String {
    let o = must(args);
    assert_eq!(o.status.code(), Some(2), "{}{}", stdout(&o), stderr(&o));
    let errs = error_lines(&o);
    assert_eq!(errs.len(), 1, "{errs:?}");
    errs[0].clone()
}
