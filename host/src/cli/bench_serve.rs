//! `must bench-serve`: time a running `must serve` (`serve::bench`) and print the figures.

use std::process::ExitCode;

use crate::serve::Address;
use crate::serve::bench::Request;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The server: HOST:PORT or unix:PATH.
    #[arg(long, value_name = "ADDR")]
    pub server: Address,
    /// Requests of the latency phase (one client, one after another).
    #[arg(long, default_value_t = 5000, value_parser = super::numbers::iterations::<usize>)]
    pub latency_requests: usize,
    /// Concurrent clients of the load phase, each with its own connection and session.
    #[arg(long, default_value_t = 8, value_parser = super::numbers::threads)]
    pub clients: i32,
    /// Requests of the load phase, all clients together.
    #[arg(long, default_value_t = 100_000, value_parser = super::numbers::iterations::<usize>)]
    pub requests: usize,
    /// A client closes its session and opens a new one after this many requests (so that
    /// the load phase opens and frees sessions too).
    #[arg(long, default_value_t = 1000, value_parser = super::numbers::iterations::<usize>)]
    pub session_requests: usize,
    /// The server's process id: its resident memory is followed over the load phase.
    #[arg(long, value_name = "PID")]
    pub server_pid: Option<u32>,
    /// Print the figures as one JSON object.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let request = Request {
        server: args.server,
        latency_requests: args.latency_requests,
        clients: args.clients,
        requests: args.requests,
        session_requests: args.session_requests,
        server_pid: args.server_pid,
    };
    let out = crate::serve::bench::run(&request)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(ExitCode::SUCCESS);
    }
    let l = &out["latency"];
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    println!(
        "latency, 1 client, {} requests: round trip p50 {:.3} ms, p99 {:.3} ms",
        request.latency_requests,
        f(&l["round_trip_p50_ms"]),
        f(&l["round_trip_p99_ms"])
    );
    for q in ["p50", "p99"] {
        println!(
            "  split at {q}: forward pass {:.3} ms, server's own work {:.3} ms, transport {:.3} ms",
            f(&l[format!("forward_{q}_ms")]),
            f(&l[format!("server_own_{q}_ms")]),
            f(&l[format!("transport_{q}_ms")])
        );
    }
    let ld = &out["load"];
    println!(
        "load, {} clients, {} requests: {:.0} requests/s, round trip p50 {:.3} ms, p99 {:.3} ms",
        request.clients,
        ld["requests"],
        f(&ld["requests_per_second"]),
        f(&ld["round_trip_p50_ms"]),
        f(&ld["round_trip_p99_ms"])
    );
    if let (Some(a), Some(b)) = (
        ld["server_rss_mib_start"].as_f64(),
        ld["server_rss_mib_end"].as_f64(),
    ) {
        println!("  server memory (VmRSS): {a:.1} MiB before, {b:.1} MiB after");
    }
    Ok(ExitCode::SUCCESS)
}
