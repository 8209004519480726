//! The run's episodes in this process's cell, every inference from `must serve`, reported
//! as a model in this process is.

use anyhow::Context;
use skill_api::Corner;

use super::Run;
use super::subject::{Evaluated, Subject, evaluate as evaluate_subject};
use crate::episode::LoopSetup;
use crate::eval::{ClosedLoop, Remote};
use crate::serve::Address;
use crate::serve::client::Client;
use crate::serve::protocol::{Goal, Hello, Opened};
use crate::task::GoalMode;

/// The model served at `address` over the episodes of `run`.
pub(super) fn evaluate(run: &Run, address: &Address) -> anyhow::Result<Evaluated> {
    let r = run.request;
    if !r.task.starts.is_empty() {
        anyhow::bail!(
            "--server: the task in {} is demonstrated in several sequences, and a server's ProGSS knows one; evaluate the model in this process (--model)",
            r.task.path.display()
        );
    }
    let mut client = Client::connect(address)?;
    let hello = client.hello()?;
    let sequence: Vec<String> = run.sequence.iter().map(|p| p.name().to_string()).collect();
    // A session opened and closed at once: the server binds the task's skills (or says why
    // it cannot) before any episode runs, and tells ProGSS's θ and margins for the report.
    let opened = client
        .open(&sequence, Goal::Corner(Corner::TopLeft))?
        .map_err(|refused| anyhow::anyhow!("the policy server at {address}: {refused}"))?;
    client
        .close(opened.session)?
        .map_err(|refused| anyhow::anyhow!("the policy server at {address}: {refused}"))?;
    // The episodes' workers connect on their own.
    drop(client);
    if r.goal_mode == GoalMode::Image && !hello.goal_image {
        anyhow::bail!(
            "--goal-mode image: the model at {address} ({}) has no goal-image path",
            hello.model
        );
    }
    let infer_every = r
        .overrides
        .infer_every
        .unwrap_or(hello.infer_every as usize);
    if infer_every == 0 || infer_every as u64 > hello.chunk_len {
        anyhow::bail!(
            "--infer-every must be between 1 and the model's chunk length {}",
            hello.chunk_len
        );
    }
    let ensemble = r.overrides.ensemble.or(hello.ensemble);
    let kind = engine::PolicyKind::from_name(&hello.kind).with_context(|| {
        format!(
            "the policy server at {address} serves a model of kind `{}`",
            hello.kind
        )
    })?;
    let setup = LoopSetup {
        infer_every,
        ensemble,
        goal_mode: r.goal_mode,
        selector: None,
        open_loop: None,
        // The watchdog is the controller's: it runs here, on the served ρ.
        rewind_after: crate::episode::rewind_window(r.overrides.rewind_after)
            .filter(|_| kind == engine::PolicyKind::Must),
    };
    let closed_loop = served_loop(&hello, &opened, &sequence, kind, &setup);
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
        setup,
    };
    evaluate_subject(run, 0, subject, |pending, on_done| {
        crate::eval::run_remote_episodes(
            run.sequence,
            &remote,
            &r.task,
            run.planned,
            pending,
            r.camera,
            r.videos,
            on_done,
        )
    })
}

/// The closed loop a served model of `kind` runs `sequence` with, for the report: `setup`
/// here, and for MuST the server's hysteresis and the θ and margins of the session it
/// `opened`.
fn served_loop(
    hello: &Hello,
    opened: &Opened,
    sequence: &[String],
    kind: engine::PolicyKind,
    setup: &LoopSetup,
) -> ClosedLoop {
    let must = kind == engine::PolicyKind::Must;
    let named = |values: &[f32]| -> Vec<(String, f32)> {
        sequence
            .iter()
            .cloned()
            .zip(values.iter().copied())
            .collect()
    };
    ClosedLoop {
        infer_every: setup.infer_every,
        rewind_after: setup.rewind_after,
        // The server's ProGSS (`--redo-after` is refused for remote).
        redo_after: (must && hello.redo_after > 1).then_some(hello.redo_after as usize),
        open_loop: None,
        ensemble: setup.ensemble,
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
        goal_mode: setup.goal_mode,
    }
}
