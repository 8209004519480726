//! `must eval --policy remote`: the run's episodes in this process's cell, every inference
//! from `must serve`, reported as `--policy model` reports the model in process.

use anyhow::Context;
use skill_api::Corner;

use super::eval::Args;
use super::eval_subject::{Evaluated, Run, Subject, evaluate as evaluate_subject};
use crate::episode::LoopSetup;
use crate::eval::{ClosedLoop, PlannedEpisode, Remote};
use crate::serve::client::Client;
use crate::serve::protocol::Goal;
use crate::task::GoalMode;

/// Flags that set what the server decides: they are `must serve`'s, not this run's.
fn refuse_server_flags(args: &Args) -> anyhow::Result<()> {
    let flags = [
        (!args.models.is_empty(), "--model"),
        (args.hysteresis.is_some(), "--hysteresis"),
        (!args.thresholds.is_empty(), "--threshold"),
        (!args.skill_hysteresis.is_empty(), "--skill-hysteresis"),
    ];
    if let Some((_, flag)) = flags.iter().find(|(given, _)| *given) {
        anyhow::bail!(
            "{flag}: with --policy remote the model and ProGSS are the server's (`must serve`); this run sets only --infer-every, --ensemble and --goal-mode"
        );
    }
    Ok(())
}

pub(super) fn evaluate(run: &Run, planned: &[PlannedEpisode]) -> anyhow::Result<Evaluated> {
    let args = run.args;
    let Some(address) = &args.server else {
        anyhow::bail!("--policy remote needs --server ADDR (HOST:PORT or unix:PATH)");
    };
    refuse_server_flags(args)?;
    let mut client = Client::connect(address)?;
    let hello = client.hello()?;
    let sequence: Vec<String> = run.sequence.iter().map(|p| p.name().to_string()).collect();
    // A session opened and closed at once: the server binds the task's skills (or says why
    // it cannot) before any episode runs, and tells ProGSS's θ and margins for the report.
    let opened = client
        .open(&sequence, Goal::Corner(Corner::TopLeft))?
        .map_err(|r| anyhow::anyhow!("the policy server at {address}: {r}"))?;
    client
        .close(opened.session)?
        .map_err(|r| anyhow::anyhow!("the policy server at {address}: {r}"))?;
    // The episodes' workers connect on their own.
    drop(client);
    if args.goal_mode == GoalMode::Image && !hello.goal_image {
        anyhow::bail!(
            "--goal-mode image: the model at {address} ({}) has no goal-image path",
            hello.model
        );
    }
    let infer_every = args.infer_every.unwrap_or(hello.infer_every as usize);
    if infer_every == 0 || infer_every as u64 > hello.chunk_len {
        anyhow::bail!(
            "--infer-every must be between 1 and the model's chunk length {}",
            hello.chunk_len
        );
    }
    let ensemble = args.ensemble.or(hello.ensemble);
    let kind = engine::PolicyKind::from_name(&hello.kind).with_context(|| {
        format!(
            "the policy server at {address} serves a model of kind `{}`",
            hello.kind
        )
    })?;
    let must = kind == engine::PolicyKind::Must;
    let named = |values: &[f32]| -> Vec<(String, f32)> {
        sequence
            .iter()
            .cloned()
            .zip(values.iter().copied())
            .collect()
    };
    let closed_loop = ClosedLoop {
        infer_every,
        ensemble,
        hysteresis: must.then_some(hello.hysteresis),
        thresholds: if must {
            named(&opened.thresholds).into_iter().collect()
        } else {
            Default::default()
        },
        skill_hysteresis: if must {
            named(&opened.margins)
                .into_iter()
                .filter(|&(_, m)| m > hello.hysteresis)
                .collect()
        } else {
            Default::default()
        },
        goal_mode: args.goal_mode,
    };
    let subject = Subject {
        label: format!("{} ({})", hello.kind, hello.model),
        kind,
        // The server's address is not the run's: a stopped run resumes against the same
        // model wherever it is served.
        policy: serde_json::json!({
            "remote": true,
            "model": hello.model,
            "closed_loop": serde_json::to_value(&closed_loop)?,
        }),
        closed_loop,
        device: hello.device.clone(),
    };
    let remote = Remote {
        address: address.clone(),
        sequence,
        skills: hello.skills.clone(),
        thresholds: opened.thresholds,
        kind,
        setup: LoopSetup {
            infer_every,
            ensemble,
            goal_mode: args.goal_mode,
            selector: None,
        },
    };
    evaluate_subject(run, 0, subject, |pending, on_done| {
        crate::eval::run_remote_episodes(
            run.sequence,
            &remote,
            run.task,
            planned,
            pending,
            args.camera.camera_noise,
            args.videos,
            on_done,
        )
    })
}
