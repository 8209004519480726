//! `must serve`: a trained model behind a socket, for a robot's controller (`crate::serve`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use backbone::PolicyKind;

use super::PluginArgs;
use crate::eval::Engine;
use crate::eval::model::{LoopOverrides, LoopSettings, bind};
use crate::plugins::Plugin;
use crate::serve::Address;
use crate::serve::server::{Listener, ServeModel, Served, serve};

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
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let reg = args.plugins.load_all()?;
    backbone::init_threads();
    let device = args.device.resolve()?;
    let engine = Engine::Auto.resolve(device)?;
    let (model, file) = backbone::load(&args.model, device)?;
    // The server lives as long as the process: what its threads share is never freed.
    let model: &'static _ = Box::leak(Box::new(model));
    let file: &'static _ = Box::leak(Box::new(file));
    let native = engine.native_of(model).map(|n| &*Box::leak(Box::new(n)));
    let skills: Vec<String> = match model.kind {
        PolicyKind::Must => model.heads.iter().map(|(n, _)| n.clone()).collect(),
        PolicyKind::SingleHead => file.skills.clone(),
    };
    for name in &skills {
        if reg.get(name).is_none() {
            anyhow::bail!("{}: {}", args.model.display(), reg.missing(name));
        }
    }
    let plugins: &'static [Plugin] = Box::leak(reg.plugins.into_boxed_slice());
    let sequence: Vec<&Plugin> = skills
        .iter()
        .filter_map(|n| plugins.iter().find(|p| p.name() == n))
        .collect();
    let settings = LoopSettings::resolve(file, &LoopOverrides::default());
    let policy = bind(model, file, &args.model, &sequence, plugins, settings.clone())?
        .with_native(native);
    let served = Served::new(ServeModel {
        policy: Box::leak(Box::new(policy)),
        file,
        dir: args.model.display().to_string(),
        device: super::device_name(device),
        settings,
        plugins,
        idle: Duration::from_secs_f64(args.idle_timeout),
        record: args.record.clone(),
    })?;
    let listeners = args
        .listen
        .iter()
        .map(Listener::bind)
        .collect::<anyhow::Result<Vec<_>>>()?;
    let on: Vec<String> = listeners.iter().map(Listener::address).collect();
    eprintln!(
        "must serve: {} ({}, {} inference on {}) on {}; protocol {}",
        args.model.display(),
        model.kind.name(),
        engine.name(),
        super::device_name(device),
        on.join(", "),
        crate::serve::protocol::VERSION
    );
    serve(served, listeners)
}
