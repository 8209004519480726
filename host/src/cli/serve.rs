//! `must serve`: a trained model behind a socket, for a robot's controller (`crate::serve`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use super::PluginArgs;
use crate::serve::Address;
use crate::serve::server::{Listener, ServeOptions, Served, serve};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The model folder to serve, with the closed-loop settings it was measured with.
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Where to listen: HOST:PORT (TCP, e.g. 127.0.0.1:7878) or unix:PATH (a Unix socket);
    /// may be given several times.
    #[arg(long = "listen", value_name = "ADDR", required = true)]
    pub listen: Vec<Address>,
    /// Free a session that no request touched for this many seconds.
    #[arg(long, value_name = "SECS", default_value_t = 300.0, value_parser = super::numbers::idle_seconds)]
    pub idle_timeout: f64,
    /// Append every request and its reply to FILE (msgpack pairs of the two messages'
    /// bytes), to replay or inspect a controller's session later.
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// What computes the inferences: `auto` (plain Rust on the CPU, libtorch on a GPU),
    /// `native` or `libtorch`.
    #[arg(long, value_enum, value_name = "ENGINE", default_value_t = crate::episode::Engine::Auto)]
    pub inference: crate::episode::Engine,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let reg = args.plugins.load_all()?;
    crate::device::init_threads();
    let device = args.device.resolve()?;
    let served = Served::load(
        &args.model,
        device,
        args.inference,
        reg,
        ServeOptions {
            idle: Duration::from_secs_f64(args.idle_timeout),
            record: args.record.clone(),
        },
    )?;
    let listeners = args
        .listen
        .iter()
        .map(Listener::bind)
        .collect::<anyhow::Result<Vec<_>>>()?;
    let on: Vec<String> = listeners.iter().map(Listener::address).collect();
    let hello = served.hello();
    eprintln!(
        "must serve: {} ({}, {} inference on {}) on {}; protocol {}",
        hello.model,
        hello.kind,
        served.engine(),
        hello.device,
        on.join(", "),
        crate::serve::protocol::VERSION
    );
    serve(served, listeners)
}
