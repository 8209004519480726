//! `must regress`: each trained skill alone, closed loop with its own head, from its own
//! scene sampler, against the regression floor its plugin declares.

use std::path::PathBuf;
use std::process::ExitCode;

use super::PluginArgs;
use crate::regress::{Regressed, Request};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The trained model.
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Skills to check (default: every skill the model has a head for); repeatable.
    #[arg(long = "skill", value_name = "NAME")]
    pub skills: Vec<String>,
    /// Episodes per skill (default: the episodes its plugin's regression floor asks for).
    #[arg(long, value_parser = super::numbers::episodes::<u32>)]
    pub episodes: Option<u32>,
    /// Seed of the run; each episode's seed is derived from it.
    #[arg(long, default_value_t = 2000)]
    pub seed: u64,
    /// Run only part I of N (from 0) of the episodes (all skills' suites, in order); the
    /// verdict is `must merge`'s, over the parts' reports.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::shard::Shard>,
    #[command(flatten)]
    pub camera: super::CameraArgs,
    /// Also start each skill from where it really took over in recorded task episodes:
    /// an `eval` output folder or its `handovers.jsonl` (repeatable). Each skill's suite
    /// then runs its sampler's episodes and as many hand-overs to it again (cycling through
    /// them, in file order), and its verdict is over both.
    #[arg(long = "starts", value_name = "PATH")]
    pub starts: Vec<PathBuf>,
    /// An earlier model of the same backbone (e.g. the one `expand` or `finetune` started
    /// from): run it on the same episodes, and fail a skill whose success is significantly
    /// below that model's (one-sided Fisher exact test, p < 0.05), whatever its floor.
    #[arg(long, value_name = "OLD_MODEL")]
    pub against: Option<PathBuf>,
    /// Folder for report.json (default: none written).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Continue a run that was stopped: keep the episodes its `--out` folder's episode log
    /// holds and run the rest.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub batch: super::BatchArgs,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let registry = args.plugins.load_all()?;
    let device = args.device.resolve()?;
    let request = Request {
        engine: args.batch.inference.resolve(device)?,
        device,
        model: args.model,
        skills: args.skills,
        episodes: args.episodes,
        seed: args.seed,
        shard: args.shard.unwrap_or(crate::shard::Shard::WHOLE),
        camera: args.camera.camera_noise,
        starts: args.starts,
        against: args.against,
        out: args.out,
        resume: args.resume,
        batch: args.batch.size,
    };
    let Regressed { report, faults } = crate::regress::run(&request, &registry)?;
    let status = report.print();
    if let Some(out) = &request.out {
        println!("wrote {}", out.join("report.json").display());
    }
    // A plugin fault says more than the floor: the skill's code failed, not its head.
    if faults > 0 {
        return Ok(crate::eval::fault_status(faults));
    }
    if !request.shard.is_whole() {
        let shard = request.shard;
        println!("shard {shard}: the verdict is `must merge`'s, over every shard's report");
        return Ok(ExitCode::SUCCESS);
    }
    Ok(status)
}
