//! The run's models in this process: each loaded, bound to the task's skills and run over
//! the same episodes, the first reported and the others its baselines.

use super::subject::{Evaluated, Subject, evaluate as evaluate_subject};
use super::{Models, Run};
use crate::episode::{LoadedModel, LoopSettings, bind};
use crate::eval::model::closed_loop;
use crate::plugins::Plugin;

/// Each of `models` over the episodes of `run`, with every loaded plugin (`plugins`) to
/// check the models' heads against.
pub(super) fn evaluate(
    run: &Run,
    plugins: &[Plugin],
    models: &Models,
) -> anyhow::Result<Vec<Evaluated>> {
    let r = run.request;
    let &Models {
        ref dirs,
        device,
        engine,
        batch,
    } = models;
    // The children of isolated plugins start while the model loads.
    let in_flight = crate::eval::episodes_in_flight(batch);
    crate::plugins::prestart(run.sequence, run.episodes * dirs.len(), in_flight);
    crate::device::init_threads();
    let mut evaluated = Vec::new();
    for (m, dir) in dirs.iter().enumerate() {
        let model = LoadedModel::load(dir, device, engine)?;
        let file = &model.file;
        let settings = LoopSettings::resolve(file, &r.overrides);
        let policy = bind(&model, dir, run.sequence, plugins, settings)?
            .with_goal_mode(r.goal_mode, dir)?
            .with_task(&r.task, dir)?;
        let lp = closed_loop(&policy, run.sequence);
        let subject = Subject {
            label: format!("{} ({})", model.kind.name(), dir.display()),
            kind: model.kind,
            policy: serde_json::json!({
                "batch": batch,
                "inference": engine.name(),
                "model": dir.display().to_string(),
                "model_file": serde_json::to_value(file)?,
                "closed_loop": serde_json::to_value(&lp)?,
            }),
            closed_loop: lp,
            device: device.name(),
        };
        evaluated.push(evaluate_subject(run, m, subject, |pending, on_done| {
            crate::eval::run_model_episodes(
                run.sequence,
                &policy,
                &r.task,
                run.planned,
                pending,
                r.camera,
                r.videos,
                batch,
                on_done,
            )
        })?);
    }
    Ok(evaluated)
}
