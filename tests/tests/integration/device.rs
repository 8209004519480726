//! `--device`: the model runs where it is told, and says so.

use must_tests::*;

/// Where libtorch sees no GPU, `--device cuda` is one error line, not a silent CPU run.
#[test]
#[cfg_attr(cuda_present, ignore = "this machine has an NVIDIA driver")]
fn cuda_is_refused_where_there_is_none() {
    for cmd in [
        &[
            "bench-model",
            "--iters",
            "2",
            "--train-steps",
            "1",
            "--device",
            "cuda",
        ][..],
        &[
            "train",
            "--data",
            "nowhere",
            "--out",
            "nowhere-model",
            "--device",
            "cuda",
        ][..],
    ] {
        let o = must(cmd);
        assert_eq!(o.status.code(), Some(2), "{cmd:?}: {}", stderr(&o));
        let e = error_lines(&o);
        assert!(e[0].contains("--device cuda"), "{cmd:?}: {e:?}");
    }
}

#[test]
fn cpu_is_used_and_reported_when_asked() {
    let o = must(&[
        "bench-model",
        "--iters",
        "3",
        "--train-steps",
        "1",
        "--batch-size",
        "4",
        "--batches",
        "1,2",
        "--device",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("on cpu"), "{}", stdout(&o));
    assert!(stdout(&o).contains("inference (batch 2,"), "{}", stdout(&o));
}

/// On a GPU machine the shipped model runs on CUDA: inference and a training step.
#[test]
#[cfg_attr(not(cuda_present), ignore = "no NVIDIA driver on this machine")]
fn the_model_runs_on_cuda() {
    let o = must(&[
        "bench-model",
        "--model",
        "models/default",
        "--iters",
        "5",
        "--train-steps",
        "2",
        "--batch-size",
        "8",
        "--device",
        "cuda",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("on cuda:0"), "{}", stdout(&o));
}
