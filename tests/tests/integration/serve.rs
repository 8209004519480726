//! `must serve` against a real server process: `eval --policy remote` writes the report
//! `eval --policy model` writes, episode for episode; the Python client replays a session
//! bit for bit; every bad request is refused by field while the other sessions go on.

use std::io::Write;
use std::os::unix::net::UnixStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use must::cell::{HEIGHT, Image, WIDTH};
use must::serve::Address;
use must::serve::client::Client;
use must::serve::protocol::{
    Envelope, Goal, ImageInput, Observation, Refusal, Reply, Request, ToolState, decode_reply,
    encode, request_value,
};
use must_tests::*;
use rmpv::Value;
use skill_api::{Corner, Pose};

/// A `must serve` process, killed when dropped.
struct Server {
    child: Child,
    address: Address,
}

impl Server {
    /// The Unix socket it listens on.
    fn socket(&self) -> std::path::PathBuf {
        match &self.address {
            Address::Unix(p) => p.clone(),
            Address::Tcp(_) => unreachable!("the tests serve on Unix sockets"),
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Serve `model` on a Unix socket in `dir`, with `extra` flags; ready when it accepts.
fn serve(dir: &Path, model: &str, extra: &[&str]) -> Server {
    let socket = dir.join(format!("{}.sock", model.replace('/', "-")));
    let listen = format!("unix:{}", socket.display());
    let child = Command::new(must_bin())
        .args(["serve", "--model", model, "--listen", &listen])
        .args(extra)
        .current_dir(repo_root())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start must serve");
    let mut server = Server {
        child,
        address: listen.parse().unwrap(),
    };
    let started = Instant::now();
    while UnixStream::connect(&socket).is_err() {
        if let Some(status) = server.child.try_wait().unwrap() {
            panic!("must serve stopped: {status}");
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "must serve never listened"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    server
}

fn eval(out: &Path, policy: &[&str]) -> serde_json::Value {
    let args = [
        &[
            "eval",
            "--task",
            "tasks/pick-n-pack.toml",
            "--episodes-per-goal",
            "1",
            "--plots",
            "1",
            "--videos",
            "1",
            "--out",
            out.to_str().unwrap(),
        ][..],
        policy,
    ]
    .concat();
    let o = must(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

/// The log's episode lines (after its run record), as values, in episode order (lockstep
/// logs them as they finish).
fn logged(out: &Path) -> Vec<serde_json::Value> {
    let mut lines: Vec<serde_json::Value> =
        std::fs::read_to_string(out.join("episodes/model-0.jsonl"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
    lines.sort_by_key(|l| l["index"].as_u64());
    lines
}

#[test]
fn remote_eval_writes_the_model_evals_report_and_python_replays_it() {
    let d = tempfile::tempdir().unwrap();
    // The plain-Rust engine for both kinds, and libtorch (what `--device cuda` runs) against
    // the in-process libtorch run of each episode alone.
    let libtorch: &[&str] = &["--inference", "libtorch"];
    for (model, replay, engine) in [
        ("models/default", true, &[][..]),
        ("models/single-head", false, &[][..]),
        ("models/default", false, libtorch),
    ] {
        let record = d.path().join("record.msgpack");
        let server_flags = [&["--record", record.to_str().unwrap()][..], engine].concat();
        let server = serve(d.path(), model, &server_flags);
        let local = d.path().join("local");
        let remote = d.path().join("remote");
        let batch: &[&str] = if engine.is_empty() {
            &[]
        } else {
            &["--batch", "1"]
        };
        let a = eval(
            &local,
            &[&["--policy", "model", "--model", model][..], engine, batch].concat(),
        );
        let b = eval(
            &remote,
            &[
                "--policy",
                "remote",
                "--server",
                &server.address.to_string(),
            ],
        );
        assert!(a["episode_results"].as_array().unwrap().len() == 4);
        assert!(
            a["episode_results"][0]["inferences"]
                .as_array()
                .unwrap()
                .len()
                > 10,
            "each inference is in the report"
        );
        assert_eq!(a, b, "{model}: the remote run's report differs");
        assert_eq!(logged(&local), logged(&remote), "{model}: the logs differ");
        assert!(remote.join("report.html").exists());
        if replay {
            // A copy: the replay's own requests are recorded too.
            let copy = d.path().join("replayed.msgpack");
            std::fs::copy(&record, &copy).unwrap();
            let python = std::env::var("MUST_PYTHON").unwrap_or_else(|_| "python3".into());
            let o = Command::new(python)
                .arg(repo_root().join("clients/python/tests/replay.py"))
                .args(["--server", &server.address.to_string()])
                .args(["--transcript", copy.to_str().unwrap()])
                .output()
                .expect("run the Python client (scripts/env.sh sets MUST_PYTHON)");
            assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
            assert!(stdout(&o).contains("every reply agrees"), "{}", stdout(&o));
        }
        std::fs::remove_dir_all(&local).unwrap();
        std::fs::remove_dir_all(&remote).unwrap();
        std::fs::remove_file(&record).unwrap();
    }
}

fn observation() -> Observation {
    let blank = Image {
        data: vec![0; 2 * HEIGHT * WIDTH],
    };
    Observation {
        step: Some(0),
        pick: ImageInput::Height(blank.clone()),
        pack: ImageInput::Height(blank),
        tool: ToolState {
            pose: Pose {
                pos: [0.0, 0.0, 0.35],
                rot: [1.0, 0.0, 0.0, 0.0],
            },
            suction_on: false,
            attached: false,
        },
    }
}

fn sequence() -> Vec<String> {
    ["flip", "pick", "pack", "push"].map(String::from).to_vec()
}

/// Set the field at `path` of a request value.
fn set(v: &mut Value, path: &[&str], to: Value) {
    let mut at = v;
    for key in path {
        let Value::Map(m) = at else {
            panic!("{key}: not a map")
        };
        at = &mut m
            .iter_mut()
            .find(|(k, _)| k.as_str() == Some(key))
            .unwrap_or_else(|| panic!("{key}: no such field"))
            .1;
    }
    *at = to;
}

/// The field a refused message names.
fn refused(client: &mut Client, bytes: Vec<u8>) -> Refusal {
    let reply = client.exchange(bytes).expect("a reply");
    match decode_reply(&reply).expect("a reply of the protocol").1 {
        Reply::Error(r) => {
            assert!(!r.message.contains('\n'), "one line: {r}");
            r
        }
        other => panic!("not refused: {other:?}"),
    }
}

fn infer_value(session: u64) -> Value {
    request_value(&Envelope {
        id: Some(9),
        request: Request::Infer {
            session,
            observation: observation(),
        },
    })
}

#[test]
fn bad_requests_are_refused_by_field_and_other_sessions_go_on() {
    let d = tempfile::tempdir().unwrap();
    let server = serve(d.path(), "models/default", &[]);
    // A session on a connection of its own, served before, between and after.
    let mut good = Client::connect(&server.address).unwrap();
    let session = good
        .open(&sequence(), Goal::Corner(Corner::TopLeft))
        .unwrap()
        .unwrap()
        .session;
    let mut still_served = || {
        let d = good.infer(session, observation()).unwrap().unwrap();
        assert_eq!(d.progress.len(), 4);
        assert!(d.chunk.len() >= 10 && d.skill.is_some());
    };
    still_served();

    let mut c = Client::connect(&server.address).unwrap();
    let mine = c
        .open(&sequence(), Goal::Corner(Corner::BottomRight))
        .unwrap()
        .unwrap()
        .session;
    let cases: Vec<(&str, Value)> = {
        let mut v = Vec::new();
        let mut shape = infer_value(mine);
        set(&mut shape, &["pick", "height"], Value::Binary(vec![0; 100]));
        v.push(("pick.height", shape));
        let mut nan = infer_value(mine);
        set(
            &mut nan,
            &["tool", "pos"],
            Value::Array(vec![Value::F64(f64::NAN), 0.into(), 0.into()]),
        );
        v.push(("tool.pos[0]", nan));
        let mut inf = infer_value(mine);
        set(
            &mut inf,
            &["tool", "rot"],
            Value::Array(vec![
                0.into(),
                Value::F32(f32::INFINITY),
                0.into(),
                1.into(),
            ]),
        );
        v.push(("tool.rot[1]", inf));
        let mut mask = infer_value(mine);
        set(
            &mut mask,
            &["pack", "mask"],
            Value::Binary(vec![7; HEIGHT * WIDTH]),
        );
        v.push(("pack.mask", mask));
        v.push(("session", infer_value(mine + 1000)));
        let mut version = infer_value(mine);
        set(&mut version, &["v"], Value::from(2));
        v.push(("v", version));
        let mut typo = infer_value(mine);
        let Value::Map(m) = &mut typo else { panic!() };
        m.push((Value::from("stpe"), Value::from(3)));
        v.push(("stpe", typo));
        let open = |goal: Goal, sequence: Vec<String>| {
            request_value(&Envelope {
                id: None,
                request: Request::Open { sequence, goal },
            })
        };
        v.push((
            "goal.instruction",
            open(Goal::Instruction("juggle the object".into()), sequence()),
        ));
        v.push((
            "sequence[1]",
            open(
                Goal::Corner(Corner::TopLeft),
                vec!["pick".into(), "fly".into()],
            ),
        ));
        v
    };
    for (field, value) in cases {
        assert_eq!(refused(&mut c, encode(&value)).field, field);
        still_served();
    }
    // Broken messages: truncated, not msgpack at all, and text instead of binary.
    let bytes = encode(&infer_value(mine));
    assert_eq!(
        refused(&mut c, bytes[..bytes.len() / 2].to_vec()).field,
        "message"
    );
    assert_eq!(refused(&mut c, b"\xc1garbage".to_vec()).field, "message");
    // A closed session is refused as an unknown one.
    assert!(c.close(mine).unwrap().is_ok());
    assert_eq!(refused(&mut c, encode(&infer_value(mine))).field, "session");
    still_served();
    // An oversized message closes its connection, and that connection alone.
    let mut big = Client::connect(&server.address).unwrap();
    assert!(big.exchange(vec![0x90; 2 << 20]).is_err());
    still_served();
    // A client gone in the middle of a request: half a frame, then the socket closes.
    {
        let raw = UnixStream::connect(server.socket()).unwrap();
        let mut w = raw.try_clone().unwrap();
        let (_ws, _) = tungstenite::client::client("ws://localhost/", raw).unwrap();
        // A masked binary frame of 60 000 bytes, of which 100 arrive.
        w.write_all(&[0x82, 0xfe, 0xea, 0x60, 1, 2, 3, 4]).unwrap();
        w.write_all(&[0u8; 100]).unwrap();
    }
    still_served();
    // Bad flags: one line, exit status 2.
    let e = one_error(&must(&[
        "serve",
        "--model",
        "models/default",
        "--listen",
        "localhost",
    ]));
    assert!(e.contains("HOST:PORT"), "{e}");
    let e = one_error(&must(&[
        "eval",
        "--task",
        "tasks/pick-n-pack.toml",
        "--policy",
        "remote",
        "--out",
        d.path().join("x").to_str().unwrap(),
    ]));
    assert!(e.contains("--server"), "{e}");
    let e = one_error(&must(&[
        "eval",
        "--task",
        "tasks/pick-n-pack.toml",
        "--policy",
        "remote",
        "--server",
        &server.address.to_string(),
        "--threshold",
        "flip=0.9",
        "--out",
        d.path().join("y").to_str().unwrap(),
    ]));
    assert!(e.contains("--threshold"), "{e}");
}

#[test]
fn idle_sessions_are_freed() {
    let d = tempfile::tempdir().unwrap();
    let server = serve(d.path(), "models/default", &["--idle-timeout", "0.2"]);
    let mut c = Client::connect(&server.address).unwrap();
    let s = c
        .open(&sequence(), Goal::Corner(Corner::TopLeft))
        .unwrap()
        .unwrap()
        .session;
    assert!(c.infer(s, observation()).unwrap().is_ok());
    // A connection that never speaks is closed after the time-out too.
    let mut silent = UnixStream::connect(server.socket()).unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let mut buf = [0u8; 1];
    silent
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    assert_eq!(
        std::io::Read::read(&mut silent, &mut buf).unwrap(),
        0,
        "closed"
    );
    // The session went the same way; the connection that spoke is closed as well, and a
    // new one is told the session is gone.
    let mut c = Client::connect(&server.address).unwrap();
    let r = c.infer(s, observation()).unwrap().unwrap_err();
    assert_eq!(r.field, "session", "{r}");
}
