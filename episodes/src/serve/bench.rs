//! Timing a running `must serve` (`must bench-serve`): one client's round trips split into
//! the forward pass, the server's own work and the transport, then several clients at once
//! for throughput, following the server's memory.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use skill_api::{Corner, Pose};

use super::Address;
use super::client::Client;
use super::protocol::{Decision, Goal, ImageInput, Observation, ToolState};
use crate::cell::{HEIGHT, Image, WIDTH, class};

/// What to time.
pub struct Request {
    pub server: Address,
    /// Requests of the latency phase (one client, one after another).
    pub latency_requests: usize,
    /// Concurrent clients of the load phase, each with its own connection and session.
    pub clients: i32,
    /// Requests of the load phase, all clients together.
    pub requests: usize,
    /// A client's requests per session in the load phase.
    pub session_requests: usize,
    /// The server's process, whose resident memory is followed.
    pub server_pid: Option<u32>,
}

/// A look like the main job's first: the long box lying in the picking tote, the tool
/// above it (the forward pass costs the same whatever the pixels are).
fn observation(step: u64) -> Observation {
    let n = HEIGHT * WIDTH;
    let mut pick = Image {
        data: vec![0; 2 * n],
    };
    for row in 18..30 {
        for col in 15..45 {
            pick.data[row * WIDTH + col] = 38;
            pick.data[n + row * WIDTH + col] = class::OBJECT;
        }
    }
    Observation {
        step: Some(step),
        pick: ImageInput::Height(pick),
        pack: ImageInput::Height(Image {
            data: vec![0; 2 * n],
        }),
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

/// One request's times, microseconds: round trip, forward pass, server.
type Times = (u64, u64, u64);

fn timed(client: &mut Client, session: u64, step: u64) -> anyhow::Result<Times> {
    let t = Instant::now();
    let d: Decision = client
        .infer(session, observation(step))?
        .map_err(|r| anyhow::anyhow!("the server refused a request: {r}"))?;
    Ok((t.elapsed().as_micros() as u64, d.forward_us, d.server_us))
}

fn open(client: &mut Client, sequence: &[String]) -> anyhow::Result<u64> {
    Ok(client
        .open(sequence, Goal::Corner(Corner::TopLeft))?
        .map_err(|r| anyhow::anyhow!("the server refused a session: {r}"))?
        .session)
}

/// The `q` quantile (0–1) of `v` (sorted here), in milliseconds.
fn quantile_ms(v: &mut [u64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable();
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i] as f64 / 1000.0
}

/// Resident memory of process `pid`, MiB.
fn rss_mib(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// Memory samples of the server: (seconds, requests done, MiB).
type Rss = Vec<(f64, usize, f64)>;

/// `requests` requests from `args.clients` clients at once: each one's round trip (µs),
/// and the server's memory each second when `follow` names its process.
fn load(
    args: &Request,
    requests: usize,
    sequence: &[String],
    follow: Option<u32>,
) -> anyhow::Result<(Vec<u64>, Rss)> {
    let clients = args.clients as usize;
    let done = AtomicUsize::new(0);
    let started = Instant::now();
    let mut rss: Rss = Vec::new();
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..clients)
            .map(|c| {
                let (done, server) = (&done, &args.server);
                let share = requests / clients + usize::from(c < requests % clients);
                s.spawn(move || -> anyhow::Result<Vec<u64>> {
                    let mut client = Client::connect(server)?;
                    let mut times = Vec::with_capacity(share);
                    let mut session = open(&mut client, sequence)?;
                    for i in 0..share {
                        if i > 0 && i % args.session_requests == 0 {
                            let _ = client.close(session)?;
                            session = open(&mut client, sequence)?;
                        }
                        times.push(timed(&mut client, session, i as u64)?.0);
                        done.fetch_add(1, Ordering::Relaxed);
                    }
                    let _ = client.close(session)?;
                    Ok(times)
                })
            })
            .collect();
        while !workers.iter().all(|w| w.is_finished()) {
            std::thread::sleep(Duration::from_millis(200));
            let now = started.elapsed().as_secs_f64();
            if let Some(m) = follow.and_then(rss_mib)
                && rss.last().is_none_or(|&(t, _, _)| now - t >= 1.0)
            {
                rss.push((now, done.load(Ordering::Relaxed), m));
            }
        }
        let mut times = Vec::new();
        for w in workers {
            match w.join() {
                Ok(t) => times.extend(t?),
                Err(_) => anyhow::bail!("a client thread panicked"),
            }
        }
        Ok((times, rss))
    })
}

/// Time the server of `args`: the figures as one JSON object, `latency` and `load`.
pub fn run(args: &Request) -> anyhow::Result<serde_json::Value> {
    let mut client = Client::connect(&args.server)?;
    let hello = client.hello()?;
    let sequence = hello.skills.clone();
    // Latency: one client, one request at a time, after a warm-up.
    let session = open(&mut client, &sequence)?;
    // The warm-up: the first passes touch pages of the model and the libraries that a
    // fresh process has not read yet.
    for step in 0..1000 {
        timed(&mut client, session, step)?;
    }
    let mut rtt = Vec::new();
    let mut forward = Vec::new();
    let mut own = Vec::new();
    let mut transport = Vec::new();
    for step in 0..args.latency_requests as u64 {
        let (r, f, s) = timed(&mut client, session, step)?;
        rtt.push(r);
        forward.push(f);
        own.push(s.saturating_sub(f));
        transport.push(r.saturating_sub(s));
    }
    let _ = client.close(session)?;
    let latency = serde_json::json!({
        "requests": args.latency_requests,
        "round_trip_p50_ms": quantile_ms(&mut rtt.clone(), 0.5),
        "round_trip_p99_ms": quantile_ms(&mut rtt, 0.99),
        "forward_p50_ms": quantile_ms(&mut forward, 0.5),
        "forward_p99_ms": quantile_ms(&mut forward, 0.99),
        "server_own_p50_ms": quantile_ms(&mut own, 0.5),
        "server_own_p99_ms": quantile_ms(&mut own, 0.99),
        "transport_p50_ms": quantile_ms(&mut transport, 0.5),
        "transport_p99_ms": quantile_ms(&mut transport, 0.99),
    });
    // Load: several clients at once, sessions opened and closed as they go; a short run
    // first, so that the memory followed is past the connections' first allocations.
    let clients = args.clients as usize;
    load(args, clients * 200, &sequence, None)?;
    let rss_start = args.server_pid.and_then(rss_mib);
    let started = Instant::now();
    let (times, rss) = load(args, args.requests, &sequence, args.server_pid)?;
    let wall = started.elapsed().as_secs_f64();
    let mut times = times;
    let rss_end = args.server_pid.and_then(rss_mib);
    let load = serde_json::json!({
        "clients": clients,
        "requests": times.len(),
        "session_requests": args.session_requests,
        "seconds": wall,
        "requests_per_second": times.len() as f64 / wall,
        "round_trip_p50_ms": quantile_ms(&mut times, 0.5),
        "round_trip_p99_ms": quantile_ms(&mut times, 0.99),
        "server_rss_mib_start": rss_start,
        "server_rss_mib_end": rss_end,
        "server_rss_mib_by_requests": rss.iter().map(|&(_, n, m)| (n, m)).collect::<Vec<_>>(),
    });
    let out = serde_json::json!({
        "server": args.server.to_string(),
        "model": hello.model,
        "device": hello.device,
        "latency": latency,
        "load": load,
    });
    Ok(out)
}
