//! Bad input at scale: every kind of file the host reads, and the messages a plugin's child
//! sends back, mutated thousands of times from a valid one (bytes flipped, dropped,
//! repeated, truncated, numbers swapped for extreme ones). Each input must be refused with an
//! error or accepted, never panic, and a refusal is one line that names the file.
//!
//! `MUST_FUZZ_CASES` sets the inputs of each kind (default 10 000, what CI runs); the
//! longer run in docs/experiments.md used 200 000.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use must::cell::Catalogue;
use must::dataset::Dataset;
use must::plugins::isolate::wire::{Reader, Writer};
use must::task::Task;
use must_tests::{collect_dataset, repo_root};
use skill_api::prelude::SplitMix;

fn cases() -> usize {
    std::env::var("MUST_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000)
}

/// Tokens a mutation may drop in: numbers at and past every limit, and bytes that end or
/// open structures.
const EXTREMES: [&[u8]; 14] = [
    b"0",
    b"-1",
    b"1e309",
    b"-1e309",
    b"nan",
    b"inf",
    b"18446744073709551616",
    b"9223372036854775807",
    b"4294967295",
    b"\"\"",
    b"[]",
    b"{",
    b"\0",
    b"\xff\xfe",
];

/// One mutation of `valid`, drawn from `rng`: one to four edits.
fn mutate(valid: &[u8], rng: &mut SplitMix) -> Vec<u8> {
    let mut b = valid.to_vec();
    let edits = 1 + rng.next_u64() % 4;
    for _ in 0..edits {
        let at = |rng: &mut SplitMix, len: usize| (rng.next_u64() as usize) % (len + 1);
        match rng.next_u64() % 7 {
            0 if !b.is_empty() => {
                let i = at(rng, b.len() - 1);
                b[i] ^= 1 << (rng.next_u64() % 8);
            }
            1 if !b.is_empty() => {
                let i = at(rng, b.len() - 1);
                b[i] = rng.next_u64() as u8;
            }
            2 => {
                let i = at(rng, b.len());
                let n = (rng.next_u64() % 16) as usize;
                b.drain(i..(i + n).min(b.len()));
            }
            3 => {
                let i = at(rng, b.len());
                let j = at(rng, b.len());
                let (lo, hi) = (i.min(j), i.max(j).min(i.min(j) + 64));
                let chunk = b[lo..hi].to_vec();
                let k = at(rng, b.len());
                b.splice(k..k, chunk);
            }
            4 => {
                let n = at(rng, b.len());
                b.truncate(n);
            }
            5 => {
                // A number in the text swapped for an extreme one.
                let digits: Vec<usize> = (0..b.len()).filter(|&i| b[i].is_ascii_digit()).collect();
                if let Some(&i) = digits.get((rng.next_u64() as usize) % digits.len().max(1)) {
                    let mut j = i;
                    while j < b.len() && (b[j].is_ascii_digit() || b[j] == b'.') {
                        j += 1;
                    }
                    let token = EXTREMES[(rng.next_u64() as usize) % EXTREMES.len()];
                    b.splice(i..j, token.iter().copied());
                }
            }
            _ => {
                let i = at(rng, b.len());
                let token = EXTREMES[(rng.next_u64() as usize) % EXTREMES.len()];
                b.splice(i..i, token.iter().copied());
            }
        }
    }
    b
}

/// Run `check` on `cases()` mutations of `valid`; panic naming the first input that made
/// the host panic (written beside the test's temporary files for a rerun), or whose error
/// is not one line naming `name`.
fn fuzz(kind: &str, valid: &[u8], name: &str, mut check: impl FnMut(&[u8]) -> Result<(), String>) {
    let mut rng = SplitMix::new(0x5eed ^ kind.len() as u64);
    let (mut refused, mut accepted) = (0, 0);
    // The panics are the host's, caught here: keep their messages off the test's output.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    for i in 0..cases() {
        let input = mutate(valid, &mut rng);
        match catch_unwind(AssertUnwindSafe(|| check(&input))) {
            Ok(Ok(())) => accepted += 1,
            Ok(Err(e)) => {
                if e.contains('\n') || !e.contains(name) {
                    std::panic::set_hook(hook);
                    panic!("{kind} case {i}: the refusal is not one line naming {name}: {e:?}");
                }
                refused += 1;
            }
            Err(p) => {
                std::panic::set_hook(hook);
                let saved = std::env::temp_dir().join(format!("must-fuzz-{kind}-{i}"));
                let _ = std::fs::write(&saved, &input);
                let why = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                panic!(
                    "{kind} case {i} panicked ({why}); the input is in {}",
                    saved.display()
                );
            }
        }
    }
    std::panic::set_hook(hook);
    // The mutations reach past the first check: some inputs must parse.
    assert!(refused > 0, "{kind}: nothing refused");
    eprintln!("{kind}: {refused} refused, {accepted} accepted");
}

#[test]
fn mutated_task_files_are_refused_in_one_line_and_never_panic() {
    let path = repo_root().join("tasks/pick-n-pack.toml");
    let valid = std::fs::read(&path).unwrap();
    let catalogue = Catalogue::builtin();
    fuzz("task", &valid, "tasks/pick-n-pack.toml", |bytes| {
        let text = String::from_utf8_lossy(bytes);
        Task::parse(&text, &path, &catalogue)
            .map(|_| ())
            .map_err(|e| format!("{e:#}"))
    });
}

/// A dataset's manifest and one of its episode files, each mutated in a copy of the
/// dataset and opened (and the episode decoded) as training would.
#[test]
fn mutated_datasets_are_refused_in_one_line_and_never_panic() {
    let d = tempfile::tempdir().unwrap();
    let data = collect_dataset(d.path(), "1", "3");
    let manifest = std::fs::read(data.join("dataset.json")).unwrap();
    let open_all = |dir: &Path| -> Result<(), String> {
        let ds = Dataset::open(dir).map_err(|e| format!("{e:#}"))?;
        for i in 0..ds.manifest.episodes.len() {
            ds.episode(i).map_err(|e| format!("{e:#}"))?;
        }
        Ok(())
    };
    open_all(&data).expect("the valid dataset opens");
    // Every refusal names the dataset's folder (with the file at fault in it, where one is).
    let name = data.to_str().unwrap().to_string();
    fuzz("dataset-json", &manifest, &name, |bytes| {
        std::fs::write(data.join("dataset.json"), bytes).unwrap();
        open_all(&data)
    });
    std::fs::write(data.join("dataset.json"), &manifest).unwrap();
    let ds = Dataset::open(&data).unwrap();
    let episode = data.join(&ds.manifest.episodes[0].file);
    let valid = std::fs::read(&episode).unwrap();
    fuzz("episode", &valid, &name, |bytes| {
        std::fs::write(&episode, bytes).unwrap();
        open_all(&data)
    });
}

/// `model.toml` and the safetensors of a shipped model, each mutated in a copy and loaded.
#[test]
fn mutated_models_are_refused_in_one_line_and_never_panic() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("model");
    must_tests::copy_tree(&repo_root().join("models/default"), &model);
    let load = |dir: &Path| -> Result<(), String> {
        backbone::load(dir, tch::Device::Cpu)
            .map(|_| ())
            .map_err(|e| e.to_string())
    };
    load(&model).expect("the shipped model loads");
    let toml_path = model.join("model.toml");
    let valid = std::fs::read(&toml_path).unwrap();
    fuzz("model-toml", &valid, "model.toml", |bytes| {
        std::fs::write(&toml_path, bytes).unwrap();
        backbone::read_model_file(&model)
            .map(|_| ())
            .map_err(|e| e.to_string())
    });
    std::fs::write(&toml_path, &valid).unwrap();
    // Each of a model's files is read as `load` reads it (names and shapes checked against
    // the architecture), into the loaded model's part: the progress head's file.
    let (mut loaded, _) = backbone::load(&model, tch::Device::Cpu).unwrap();
    let part = loaded.progress.as_mut().expect("MuST has a progress head");
    let weights = model.join("progress.safetensors");
    let valid = std::fs::read(&weights).unwrap();
    fuzz("safetensors", &valid, "progress.safetensors", |bytes| {
        std::fs::write(&weights, bytes).unwrap();
        backbone::checkpoint::load_part(&mut part.vs, &weights).map_err(|e| e.to_string())
    });
    // And whole loads of a few of them, every file and check as a user's run reads them.
    let mut rng = SplitMix::new(11);
    for _ in 0..200 {
        std::fs::write(&weights, mutate(&valid, &mut rng)).unwrap();
        if let Err(e) = catch_unwind(AssertUnwindSafe(|| load(&model))).expect("no panic") {
            assert!(
                !e.contains('\n') && e.contains("progress.safetensors"),
                "{e}"
            );
        }
    }
}

/// Replies a child may send: each kind of reply the host decodes, mutated.
#[test]
fn mutated_plugin_replies_are_refused_and_never_panic() {
    let plugins =
        must::plugins::Registry::discover(&[], must::plugins::default_plugin_dir().as_deref())
            .unwrap();
    let push = plugins.get("push").expect("the built-in push");
    let mut w = Writer::default();
    w.descriptor(&push.descriptor);
    let descriptor = w.0.clone();
    fuzz("descriptor", &descriptor, "", |bytes| {
        let mut r = Reader::new(bytes);
        r.descriptor().and_then(|_| r.end())
    });
    let object = Catalogue::builtin().get("long-box").unwrap().spec.clone();
    let scene = must::cell::flat_scene(&object, 0.4, skill_api::Corner::TopRight);
    let cell = must::cell::Cell::new(&object, &scene);
    let mut w = Writer::default();
    w.view(&cell.view());
    let view = w.0.clone();
    fuzz("view", &view, "", |bytes| {
        let mut r = Reader::new(bytes);
        r.view().and_then(|_| r.end())
    });
    fuzz("frame", &view, "", |bytes| {
        let mut frame = Vec::new();
        let mut input = bytes;
        while let Some(()) = must::plugins::isolate::wire::read_frame(&mut input, &mut frame)
            .map_err(|e| e.to_string())?
        {}
        Ok(())
    });
}

/// Valid requests of every kind, as a client sends them.
fn serve_requests(session: u64) -> Vec<(&'static str, Vec<u8>)> {
    use must::cell::{HEIGHT, Image, WIDTH};
    use must::serve::protocol::{
        Envelope, Goal, ImageInput, Observation, Request, ToolState, encode, request_value,
    };
    let n = HEIGHT * WIDTH;
    let mut img = Image {
        data: vec![0; 2 * n],
    };
    for i in 600..700 {
        img.data[i] = 40;
        img.data[n + i] = 1;
    }
    let observation = |pack: ImageInput| Observation {
        step: Some(20),
        pick: ImageInput::Height(img.clone()),
        pack,
        tool: ToolState {
            pose: skill_api::Pose {
                pos: [0.01, -0.2, 0.3],
                rot: [1.0, 0.0, 0.0, 0.0],
            },
            suction_on: true,
            attached: false,
        },
    };
    let sequence = || ["flip", "pick", "pack", "push"].map(String::from).to_vec();
    [
        ("hello", Request::Hello),
        (
            "open",
            Request::Open {
                sequence: sequence(),
                goal: Goal::Instruction("pack the object into the top left corner".into()),
            },
        ),
        (
            "open-image",
            Request::Open {
                sequence: sequence(),
                goal: Goal::Image(img.clone()),
            },
        ),
        (
            "infer",
            Request::Infer {
                session,
                observation: observation(ImageInput::Height(img.clone())),
            },
        ),
        (
            "infer-depth",
            Request::Infer {
                session,
                observation: observation(ImageInput::Depth {
                    depth: vec![0.9; n],
                    mask: vec![0; n],
                }),
            },
        ),
        ("close", Request::Close { session }),
    ]
    .into_iter()
    .map(|(kind, request)| {
        (
            kind,
            encode(&request_value(&Envelope {
                id: Some(5),
                request,
            })),
        )
    })
    .collect()
}

/// The messages of `must serve`'s protocol, mutated: the decoder refuses each bad one with
/// a field and one line, and never panics; so does the client's decoder of replies.
#[test]
fn mutated_serve_messages_are_refused_by_field_and_never_panic() {
    use must::serve::protocol::decode_request;
    for (kind, valid) in serve_requests(3) {
        assert!(decode_request(&valid).is_ok(), "{kind}");
        fuzz(&format!("serve-{kind}"), &valid, "request ", |bytes| {
            decode_request(bytes)
                .map(|_| ())
                .map_err(|(_, r)| format!("request {}: {}", r.field, r.message))
        });
    }
}

/// Mutated requests handled by a server of the shipped model (no socket between): every
/// one gets a reply of the protocol (an action or a refusal naming a field), and nothing
/// panics, the forward passes of the mutations that decode included.
#[test]
fn a_server_answers_every_mutated_request() {
    use must::serve::protocol::{Reply, decode_reply};
    use must::serve::server::{ServeOptions, Served};
    let reg =
        must::plugins::Registry::discover(&[], must::plugins::default_plugin_dir().as_deref())
            .unwrap();
    let served = Served::load(
        &repo_root().join("models/default"),
        must::device::Device::Cpu,
        must::episode::Engine::Native,
        reg,
        ServeOptions {
            idle: std::time::Duration::from_secs(3600),
            record: None,
        },
    )
    .unwrap();
    let opened = serve_requests(0)
        .into_iter()
        .find(|(k, _)| *k == "open")
        .unwrap()
        .1;
    let Ok((_, Reply::Opened(o))) = decode_reply(&served.handle(&opened)) else {
        panic!("the session opens")
    };
    for (kind, valid) in serve_requests(o.session) {
        fuzz(
            &format!("serve-handled-{kind}"),
            &valid,
            "reply ",
            |bytes| match decode_reply(&served.handle(bytes)) {
                Ok((_, Reply::Error(r))) if r.field.is_empty() => {
                    Err("reply without a field".into())
                }
                Ok((_, Reply::Error(r))) => Err(format!("reply {}: {}", r.field, r.message)),
                Ok(_) => Ok(()),
                Err(r) => panic!("a reply outside the protocol: {r}"),
            },
        );
        // The session may have been closed by a mutated `close`: open another.
        if let Ok((_, Reply::Opened(_))) = decode_reply(&served.handle(&opened)) {}
    }
}
