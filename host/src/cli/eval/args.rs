//! `must eval`'s flags.

use std::path::PathBuf;

use crate::cli::{BatchArgs, CameraArgs, DeviceArgs, PluginArgs, numbers};
use crate::episode::DisturbKind;
use crate::task::GoalMode;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// The plugins' scripted experts, skills switched by their success tests.
    Expert,
    /// A trained model (`--model`): MuST with ProGSS, or a single-head baseline.
    Model,
    /// A model behind `must serve` (`--server`): the cell runs here, every inference there.
    Remote,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task file (TOML), e.g. tasks/pick-n-pack.toml.
    #[arg(long, value_name = "FILE")]
    pub task: PathBuf,
    /// Who acts.
    #[arg(long, value_enum, default_value_t = Policy::Expert)]
    pub policy: Policy,
    /// Episodes for each goal corner (and each object).
    #[arg(long, value_parser = numbers::episodes_per_goal, default_value_t = 10)]
    pub episodes_per_goal: u64,
    /// Seed of the run; each episode's seed is derived from it.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Comma-separated object names (default: the task's objects).
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub objects: Vec<String>,
    /// Model folder(s) for `--policy model`. With several, the first is reported and the
    /// others are evaluated on the same episodes as its baselines.
    #[arg(long = "model", value_name = "DIR")]
    pub models: Vec<PathBuf>,
    /// The policy server for `--policy remote`: HOST:PORT or unix:PATH.
    #[arg(long, value_name = "ADDR")]
    pub server: Option<crate::serve::Address>,
    /// Control steps between inferences (each runs that many actions of the chunk).
    /// Default: the model's own `[closed_loop]` setting (10 for the shipped models).
    #[arg(long, value_parser = numbers::iterations::<usize>)]
    pub infer_every: Option<usize>,
    /// Closed loop (a chunk every `--infer-every` steps) or open loop (one look a skill,
    /// its whole trajectory run unobserved: a model made by `must open-loop`). Default: what
    /// the model's heads were made for.
    #[arg(long, value_enum, value_name = "MODE")]
    pub control: Option<crate::episode::Control>,
    /// ProGSS hysteresis: a skill before the one running is taken up again only when its
    /// progress falls below θ minus this (0: the paper's rule, back as soon as ρ < θ).
    /// Default: the model's own setting (0 for the shipped models).
    #[arg(long, value_parser = numbers::fraction_f32, value_name = "MARGIN")]
    pub hysteresis: Option<f32>,
    /// ProGSS termination threshold θ for a skill, replacing its plugin's own for this run
    /// (e.g. `flip=0.99`); may be given several times.
    #[arg(long = "threshold", value_name = "SKILL=θ", value_parser = parse_threshold)]
    pub thresholds: Vec<(String, f32)>,
    /// ProGSS hysteresis of one skill (e.g. `center=0.4`), replacing the model's own for it;
    /// may be given several times.
    #[arg(long = "skill-hysteresis", value_name = "SKILL=MARGIN", value_parser = parse_threshold)]
    pub skill_hysteresis: Vec<(String, f32)>,
    /// Closed loop, MuST: once ρ has not risen for this many control steps while the tool
    /// is held at the workspace's edge, the tool goes back, suction off, to where the chosen
    /// skill was taken over, and the model looks again (0: never).
    #[arg(long, value_name = "STEPS")]
    pub rewind_after: Option<u64>,
    /// ProGSS, MuST: a skill done before the one running is taken up again only once its ρ
    /// has read under its θ at this many looks in a row, or has fallen 0.4 under it, or
    /// within 3 looks of ProGSS first reaching a skill [default: 5; 1 is the paper's rule,
    /// at the first look]
    #[arg(long, value_name = "LOOKS", value_parser = numbers::iterations::<usize>)]
    pub redo_after: Option<usize>,
    /// How the models are told the goal: the instruction, or the goal image (the empty
    /// packing tote with the goal corner marked; a model trained with goal images only).
    #[arg(long, value_enum, default_value_t = GoalMode::Language)]
    pub goal_mode: GoalMode,
    /// Progress plots to draw (for the first episodes), per MuST model.
    #[arg(long, value_parser = numbers::items, default_value_t = 4)]
    pub plots: usize,
    /// Episodes to animate for report.html (the first ones), per model: both camera views
    /// at every inference with the step, the chosen skill and each ρ drawn on.
    #[arg(long, value_parser = numbers::items, default_value_t = 2)]
    pub videos: usize,
    /// Run only part I of N (from 0) of the episodes; `must merge` joins the parts' reports
    /// into the whole run's.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::shard::Shard>,
    #[command(flatten)]
    pub camera: CameraArgs,
    /// Disturb episodes, the world changes ProGSS should recover from (comma-separated):
    /// `knock-back` (after flip succeeded, the object leans on the wall again),
    /// `pre-flipped` (it starts lying pickable), `drop` (the cup lets go mid-carry over the
    /// picking tote), `nudge` (the packed object is shoved out of its corner). Each episode
    /// draws at most one, and its moment, from its own seed; a kind named twice is drawn
    /// twice as often.
    #[arg(long, value_enum, value_delimiter = ',', value_name = "KINDS")]
    pub disturb: Vec<DisturbKind>,
    /// Chance that an episode is disturbed (by one of `--disturb`'s kinds, drawn uniformly).
    #[arg(long, value_parser = numbers::fraction_f32, default_value_t = 1.0, value_name = "RATE")]
    pub disturb_rate: f32,
    /// Output folder for report.json and report.md.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Continue a run that was stopped: keep the episodes its `episodes/` log holds, run
    /// the rest, and write the report the uninterrupted run would have written.
    #[arg(long)]
    pub resume: bool,
    #[cfg(feature = "experiments")]
    #[command(flatten)]
    pub experimental: crate::cli::experiments::EvalArgs,
    #[command(flatten)]
    pub batch: BatchArgs,
    #[command(flatten)]
    pub device: DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

/// `SKILL=θ` of `--threshold`.
fn parse_threshold(s: &str) -> Result<(String, f32), String> {
    let (skill, theta) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected SKILL=θ, e.g. flip=0.99"))?;
    let theta: f32 = theta
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: θ `{theta}` is not a number"))?;
    Ok((skill.trim().to_string(), theta))
}

impl Args {
    /// `--ensemble` (experimental), where built.
    pub fn ensemble(&self) -> Option<f32> {
        #[cfg(feature = "experiments")]
        return self.experimental.ensemble;
        #[cfg(not(feature = "experiments"))]
        None
    }
}
