//! The command line: one file per command, each turning raw arguments into a run.

mod batch_args;
mod bench;
#[cfg(feature = "train")]
mod bench_model;
mod bench_serve;
mod camera_args;
mod collect;
mod compare;
mod device_args;
mod eval;
#[cfg(feature = "train")]
mod expand;
#[cfg(feature = "experiments")]
mod experiments;
mod inspect;
mod join;
mod map_sequences;
mod merge;
mod new_skill;
mod numbers;
#[cfg(feature = "train")]
mod open_loop;
mod plugin_args;
mod regress;
mod serve;
mod skills;
#[cfg(feature = "train")]
mod train;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

pub use self::batch_args::BatchArgs;
pub use self::camera_args::CameraArgs;
pub use self::device_args::DeviceArgs;
pub use self::plugin_args::PluginArgs;

/// MuST: chains of skill plugins over one shared backbone, in a rapier3d cell.
#[derive(Debug, Parser)]
#[command(name = "must", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// List the discovered skill plugins.
    Skills(skills::Args),
    /// Record expert demonstrations of a task into a dataset.
    Collect(collect::Args),
    /// Train MuST or the single-head baseline on a dataset.
    #[cfg(feature = "train")]
    Train(train::Args),
    /// Run closed-loop episodes and report per-skill and task completion.
    Eval(eval::Args),
    /// Add a skill to a trained model: its head and progress output, the backbone frozen.
    #[cfg(feature = "train")]
    Expand(expand::ExpandArgs),
    /// Refine one skill's head (and progress output) of a trained model, all else frozen.
    #[cfg(feature = "train")]
    Finetune(expand::FinetuneArgs),
    /// Retrain a model's heads, all else frozen, to give each skill's whole trajectory
    /// from one look (`eval` then runs it open loop).
    #[cfg(feature = "train")]
    OpenLoop(open_loop::Args),
    /// Run each trained skill alone, closed loop, against its plugin's regression floor.
    Regress(regress::Args),
    /// Pool eval reports (seed sets, training draws) into one table with intervals and tests.
    Compare(compare::Args),
    /// Join the shards of a sharded collect, eval or regress into the whole run's output.
    Merge(merge::Args),
    /// Write a new skill plugin crate that builds outside this repository.
    NewSkill(new_skill::Args),
    /// Check a dataset end to end and summarise it.
    Inspect(inspect::Args),
    /// Join datasets of different tasks (their skills united) into one to train on.
    Join(join::Args),
    /// Give a trained MuST the map of a task's demonstrated sequences (paper Alg. 1).
    MapSequences(map_sequences::Args),
    /// Measure the model: inference latency at batch 1 and training samples/s.
    #[cfg(feature = "train")]
    BenchModel(bench_model::Args),
    /// Measure the cell: control steps per second and camera render time.
    Bench(bench::Args),
    /// Serve a trained model over a socket (msgpack over websockets) for a robot's controller.
    Serve(serve::Args),
    /// Time a running `must serve`: latency split, throughput under several clients, memory.
    BenchServe(bench_serve::Args),
}

/// Parse the arguments and run the command. Usage errors come back as `Err` (exit 2).
pub fn run() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.command {
        Command::Skills(a) => skills::run(a),
        Command::Collect(a) => collect::run(a),
        #[cfg(feature = "train")]
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
        #[cfg(feature = "train")]
        Command::Expand(a) => expand::run_expand(a),
        #[cfg(feature = "train")]
        Command::Finetune(a) => expand::run_finetune(a),
        #[cfg(feature = "train")]
        Command::OpenLoop(a) => open_loop::run(a),
        Command::Regress(a) => regress::run(a),
        Command::Compare(a) => compare::run(a),
        Command::Merge(a) => merge::run(a),
        Command::NewSkill(a) => new_skill::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::Join(a) => join::run(a),
        Command::MapSequences(a) => map_sequences::run(a),
        Command::Bench(a) => bench::run(a),
        #[cfg(feature = "train")]
        Command::BenchModel(a) => bench_model::run(a),
        Command::Serve(a) => serve::run(a),
        Command::BenchServe(a) => bench_serve::run(a),
    }
}
