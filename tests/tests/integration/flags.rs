//! Every numeric flag of every command, found by walking the CLI's definition (so a flag
//! added later is covered without a line here), given mutated values: each is parsed as the
//! `must` binary parses it, thousands of times, and must be refused in one line naming the
//! flag or accepted as a finite number, never panic. Then each flag's smallest and largest
//! accepted values run the real command on small inputs: none may panic or crash where it
//! starts its work (a run still going after a few seconds is stopped; what it was asked for
//! is then merely long).
//!
//! `MUST_FUZZ_CASES` sets the values tried per flag (default 10 000).

use std::any::TypeId;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use clap::CommandFactory;
use must::cli::Cli;
use must_tests::{collect_dataset, must_bin, repo_root};
use skill_api::prelude::SplitMix;

fn cases() -> usize {
    std::env::var("MUST_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000)
}

/// A numeric flag: its command, its long name, and whether it takes whole numbers.
#[derive(Clone, Debug)]
struct Flag {
    command: String,
    long: String,
    whole: bool,
}

/// Every flag whose value clap parses into a number.
fn numeric_flags() -> Vec<Flag> {
    let whole = [
        TypeId::of::<u8>(),
        TypeId::of::<u16>(),
        TypeId::of::<u32>(),
        TypeId::of::<u64>(),
        TypeId::of::<usize>(),
        TypeId::of::<i32>(),
        TypeId::of::<i64>(),
    ];
    let real = [TypeId::of::<f32>(), TypeId::of::<f64>()];
    let mut out = Vec::new();
    for sub in Cli::command().get_subcommands() {
        for arg in sub.get_arguments() {
            let (Some(long), true) = (arg.get_long(), arg.get_action().takes_values()) else {
                continue;
            };
            let id = arg.get_value_parser().type_id();
            let is_whole = whole.iter().any(|t| id == *t);
            if is_whole || real.iter().any(|t| id == *t) {
                out.push(Flag {
                    command: sub.get_name().to_string(),
                    long: long.to_string(),
                    whole: is_whole,
                });
            }
        }
    }
    out
}

/// What a command needs beside the flag under test to parse (and, in `run_at`, to run
/// briefly): `(flag, value)` pairs, `{out}` and `{data}` standing for a fresh output folder
/// and a small dataset.
fn base_args(command: &str) -> Vec<(&'static str, &'static str)> {
    match command {
        "collect" => vec![
            ("--task", "tasks/pick-n-pack.toml"),
            ("--episodes", "1"),
            ("--out", "{out}"),
        ],
        "train" => vec![
            ("--data", "{data}"),
            ("--out", "{out}"),
            ("--steps", "2"),
            ("--batch-size", "4"),
            ("--threads", "1"),
        ],
        "eval" => vec![
            ("--task", "tasks/pick-n-pack.toml"),
            ("--policy", "model"),
            ("--model", "models/default"),
            ("--episodes-per-goal", "1"),
            ("--videos", "0"),
            ("--plots", "0"),
            ("--out", "{out}"),
        ],
        "expand" => vec![
            ("--model", "models/base"),
            ("--skill", "center"),
            ("--task", "tasks/center-n-pack.toml"),
            ("--episodes", "2"),
            ("--steps", "2"),
            ("--out", "{out}"),
        ],
        "finetune" => vec![
            ("--model", "models/default"),
            ("--skill", "center"),
            ("--task", "tasks/center-n-pack.toml"),
            ("--episodes", "2"),
            ("--steps", "2"),
            ("--out", "{out}"),
        ],
        "open-loop" => vec![
            ("--model", "models/base"),
            ("--data", "{data}"),
            ("--steps", "2"),
            ("--batch-size", "4"),
            ("--out", "{out}"),
        ],
        "regress" => vec![
            ("--model", "models/default"),
            ("--skill", "pick"),
            ("--episodes", "1"),
        ],
        "bench" => vec![("--steps", "10"), ("--renders", "1"), ("--episodes", "1")],
        "skills" => vec![],
        "bench-model" => vec![
            ("--model", "models/default"),
            ("--iters", "2"),
            ("--train-steps", "1"),
            ("--batches", "1"),
            ("--batch-size", "2"),
        ],
        "serve" => vec![
            ("--model", "models/default"),
            ("--listen", "unix:{out}.sock"),
        ],
        // No server there: the run ends at its first connection, after its flags parsed.
        "bench-serve" => vec![("--server", "unix:{out}.sock")],
        other => panic!("no base arguments for `must {other}`: add them here"),
    }
}

/// `must <command> <base args but the flag's> --<flag>=<value>`, placeholders filled in.
fn argv(flag: &Flag, value: &str, out: &Path, data: &Path) -> Vec<String> {
    let fill = |v: &str| {
        v.replace("{out}", out.to_str().unwrap())
            .replace("{data}", data.to_str().unwrap())
    };
    let mut a = vec!["must".to_string(), flag.command.clone()];
    for (f, v) in base_args(&flag.command) {
        if f.trim_start_matches("--") != flag.long {
            a.extend([f.to_string(), fill(v)]);
        }
    }
    // `--flag=VALUE`, so that a value starting with `-` is the flag's rather than read as
    // another flag.
    a.push(format!("--{}={value}", flag.long));
    a
}

/// Values a mutation starts from: every edge a number has.
const SEEDS: [&str; 24] = [
    "0",
    "1",
    "2",
    "-1",
    "0.5",
    "1e-3",
    "3e-3",
    "10",
    "100",
    "1000",
    "65536",
    "1000000",
    "100000000",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "18446744073709551615",
    "18446744073709551616",
    "1e308",
    "1e309",
    "NaN",
    "inf",
    "-inf",
    "",
];

/// One mutated value: a seed, then up to three edits (a character changed, dropped or
/// doubled; a sign, an exponent, a point or spaces added).
fn mutated(rng: &mut SplitMix) -> String {
    let mut v: Vec<char> = SEEDS[(rng.next_u64() as usize) % SEEDS.len()]
        .chars()
        .collect();
    for _ in 0..rng.next_u64() % 4 {
        let at = (rng.next_u64() as usize) % (v.len() + 1);
        match rng.next_u64() % 8 {
            0 if at < v.len() => {
                v[at] = char::from(b"0123456789-+.eE x"[(rng.next_u64() % 17) as usize])
            }
            1 if at < v.len() => {
                v.remove(at);
            }
            2 if at < v.len() => {
                let c = v[at];
                v.insert(at, c);
            }
            3 => v.insert(0, '-'),
            4 => v.extend("e99".chars()),
            5 => v.insert(at, '.'),
            6 => v.insert(0, ' '),
            _ => v.insert(at, char::from(b'0' + (rng.next_u64() % 10) as u8)),
        }
    }
    v.into_iter().collect()
}

/// Parse `argv` as `must` does: `Ok(())` if accepted, else its error lines. The command's
/// definition is built once (building it per parse would cost most of the test's time).
fn parse(argv: &[String]) -> Result<(), String> {
    use clap::FromArgMatches;
    thread_local! {
        static COMMAND: std::cell::RefCell<clap::Command> = std::cell::RefCell::new(Cli::command());
    }
    COMMAND
        .with(|c| {
            let matches = c.borrow_mut().try_get_matches_from_mut(argv)?;
            Cli::from_arg_matches(&matches)
        })
        .map(|_| ())
        .map_err(|e| {
            e.to_string()
                .lines()
                .filter(|l| l.starts_with("error:"))
                .collect::<Vec<_>>()
                .join("\n")
        })
}

#[test]
fn every_numeric_flag_refuses_bad_values_in_one_line_and_never_panics() {
    let flags = numeric_flags();
    assert!(
        flags.len() >= 40,
        "found only {} numeric flags",
        flags.len()
    );
    let (out, data) = (Path::new("out-x"), Path::new("data-x"));
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let mut failures = Vec::new();
    for flag in &flags {
        if ["1", "0.5", "0.1"]
            .iter()
            .all(|v| parse(&argv(flag, v, out, data)).is_err())
        {
            failures.push(format!(
                "--{} of `must {}` accepts none of 1, 0.5 and 0.1 with its base arguments: {:?}",
                flag.long,
                flag.command,
                parse(&argv(flag, "1", out, data))
            ));
            continue;
        }
        let mut rng = SplitMix::new(0xf1a6 ^ flag.long.len() as u64);
        let (mut refused, mut accepted) = (0, 0);
        for _ in 0..cases() {
            let value = mutated(&mut rng);
            let args = argv(flag, &value, out, data);
            match catch_unwind(AssertUnwindSafe(|| parse(&args))) {
                Ok(Ok(())) => {
                    let number: Result<f64, _> = value.trim().parse();
                    if !number.is_ok_and(f64::is_finite) {
                        failures.push(format!(
                            "{} --{} {value:?}: accepted",
                            flag.command, flag.long
                        ));
                    }
                    accepted += 1;
                }
                Ok(Err(e)) => {
                    if e.lines().count() != 1 || !e.contains(&format!("--{}", flag.long)) {
                        failures.push(format!(
                            "{} --{} {value:?}: not one line naming the flag: {e:?}",
                            flag.command, flag.long
                        ));
                    }
                    refused += 1;
                }
                Err(_) => failures.push(format!(
                    "{} --{} {value:?}: panicked",
                    flag.command, flag.long
                )),
            }
        }
        if refused == 0 || accepted == 0 {
            failures.push(format!(
                "--{}: {refused} refused, {accepted} accepted",
                flag.long
            ));
        }
    }
    std::panic::set_hook(hook);
    assert!(
        failures.is_empty(),
        "{} failures, e.g. {:#?}",
        failures.len(),
        &failures[..failures.len().min(10)]
    );
}

/// The smallest and largest of a set of edge values that a flag accepts.
fn accepted_extremes(flag: &Flag) -> Vec<String> {
    let (out, data) = (Path::new("out-x"), Path::new("data-x"));
    // The seeds of the mutations that are finite numbers, and a few edges of the ranges.
    let extra = ["1e-9", "0.001", "0.1", "0.2", "86400", "1e6"];
    let candidates: Vec<&str> = SEEDS
        .iter()
        .copied()
        .filter(|v| v.parse::<f64>().is_ok_and(f64::is_finite))
        .chain(extra)
        .collect();
    let mut ok: Vec<(f64, &str)> = candidates
        .iter()
        .filter(|v| !flag.whole || !v.contains(['e', '.']))
        .filter(|v| parse(&argv(flag, v, out, data)).is_ok())
        .map(|v| (v.parse::<f64>().unwrap(), *v))
        .collect();
    ok.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut ends: Vec<String> = ok
        .first()
        .into_iter()
        .chain(ok.last())
        .map(|(_, v)| v.to_string())
        .collect();
    ends.dedup();
    ends
}

/// Run `must` with `args` for at most `limit`: its exit code (None if stopped or killed by
/// a signal) and stderr.
fn run_for(args: &[String], limit: Duration) -> (Option<i32>, Option<i32>, String) {
    let dir = tempfile::tempdir().unwrap();
    let err_path = dir.path().join("stderr");
    let mut child = Command::new(must_bin())
        .args(&args[1..])
        .current_dir(repo_root())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&err_path).unwrap())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    use std::os::unix::process::ExitStatusExt;
    let stderr = std::fs::read_to_string(&err_path).unwrap_or_default();
    (
        status.and_then(|s| s.code()),
        status.and_then(|s| s.signal()),
        stderr,
    )
}

#[test]
fn every_numeric_flag_at_its_extremes_starts_without_a_panic() {
    let d = tempfile::tempdir().unwrap();
    let data = collect_dataset(d.path(), "1", "3");
    let runs: Vec<(Flag, String)> = numeric_flags()
        .into_iter()
        .flat_map(|flag| {
            accepted_extremes(&flag)
                .into_iter()
                .map(move |v| (flag.clone(), v))
        })
        .collect();
    assert!(runs.len() >= 40, "only {} runs", runs.len());
    // Two at a time: most runs wait on their time limit or on a process starting.
    let failures = std::sync::Mutex::new(Vec::new());
    let next = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for _ in 0..2 {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some((flag, value)) = runs.get(i) else {
                        break;
                    };
                    let out = d.path().join(format!("out-{i}"));
                    let args = argv(flag, value, &out, &data);
                    let (code, signal, stderr) = run_for(&args, Duration::from_secs(1));
                    if code == Some(101) || signal.is_some() || stderr.contains("panicked") {
                        failures.lock().unwrap().push(format!(
                            "must {} --{}={value}: exit {code:?}, signal {signal:?}: {}",
                            flag.command,
                            flag.long,
                            stderr.lines().rev().take(3).collect::<Vec<_>>().join(" | ")
                        ));
                    }
                }
            });
        }
    });
    let failures = failures.into_inner().unwrap();
    assert!(failures.is_empty(), "{failures:#?}");
}
