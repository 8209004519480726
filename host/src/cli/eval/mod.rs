//! `must eval`: closed-loop episodes, the paper's table, `report.json`, `report.md` and
//! `report.html`.

mod args;

use std::process::ExitCode;

pub use self::args::{Args, Policy};
use crate::cell::Catalogue;
use crate::episode::LoopOverrides;
use crate::eval::fault_status;
use crate::eval::run::{Acting, Finished, Models, Request};
use crate::task::{GoalMode, Task, resolve_objects};

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let catalogue = Catalogue::builtin();
    let task = Task::load(&args.task, &catalogue)?;
    let objects = resolve_objects(&args.objects, &task, &catalogue)?;
    let (registry, sequence) = args.plugins.load_for_task(&task)?;
    let sequence: Vec<&_> = sequence.iter().collect();
    refuse_flags_of_others(&args)?;
    let ensemble = args.ensemble();
    let acting = match args.policy {
        Policy::Expert => Acting::Experts,
        Policy::Model => {
            // Where the models run, checked before anything is written.
            let device = args.device.resolve()?;
            Acting::Models(Models {
                engine: args.batch.inference.resolve(device)?,
                device,
                dirs: args.models,
                batch: args.batch.size,
            })
        }
        Policy::Remote => Acting::Remote(args.server.ok_or_else(|| {
            anyhow::anyhow!("--policy remote needs --server ADDR (HOST:PORT or unix:PATH)")
        })?),
    };
    let request = Request {
        task,
        objects,
        acting,
        episodes_per_goal: args.episodes_per_goal,
        seed: args.seed,
        overrides: LoopOverrides {
            infer_every: args.infer_every,
            ensemble,
            hysteresis: args.hysteresis,
            thresholds: args.thresholds,
            skill_hysteresis: args.skill_hysteresis,
            control: args.control,
            rewind_after: args.rewind_after,
            redo_after: args.redo_after,
        },
        goal_mode: args.goal_mode,
        plots: args.plots,
        videos: args.videos,
        shard: args.shard.unwrap_or(crate::shard::Shard::WHOLE),
        camera: args.camera.camera_noise,
        disturb: args.disturb,
        disturb_rate: args.disturb_rate,
        out: args.out,
        resume: args.resume,
    };
    let Finished { plugin_faults, .. } =
        crate::eval::run::run(&request, &registry.plugins, &sequence)?;
    Ok(fault_status(plugin_faults))
}

/// Refuse the flags that another policy than `--policy`'s reads: they would be silently
/// ignored.
fn refuse_flags_of_others(args: &Args) -> anyhow::Result<()> {
    let (flags, why) = match args.policy {
        Policy::Model => return Ok(()),
        Policy::Expert => (
            vec![
                (!args.models.is_empty(), "--model"),
                (args.server.is_some(), "--server"),
                (args.infer_every.is_some(), "--infer-every"),
                (args.ensemble().is_some(), "--ensemble"),
                (args.hysteresis.is_some(), "--hysteresis"),
                (!args.thresholds.is_empty(), "--threshold"),
                (!args.skill_hysteresis.is_empty(), "--skill-hysteresis"),
                (args.goal_mode != GoalMode::Language, "--goal-mode"),
                (args.control.is_some(), "--control"),
                (args.rewind_after.is_some(), "--rewind-after"),
                (args.redo_after.is_some(), "--redo-after"),
            ],
            " is for --policy model or remote; --policy expert runs the plugins' experts",
        ),
        Policy::Remote => (
            vec![
                (!args.models.is_empty(), "--model"),
                (args.hysteresis.is_some(), "--hysteresis"),
                (!args.thresholds.is_empty(), "--threshold"),
                (!args.skill_hysteresis.is_empty(), "--skill-hysteresis"),
                (args.control.is_some(), "--control"),
                (args.redo_after.is_some(), "--redo-after"),
            ],
            ": with --policy remote the model and ProGSS are the server's (`must serve`); this run sets only --infer-every, --ensemble, --rewind-after and --goal-mode",
        ),
    };
    match flags.iter().find(|(given, _)| *given) {
        Some((_, flag)) => anyhow::bail!("{flag}{why}"),
        None => Ok(()),
    }
}
