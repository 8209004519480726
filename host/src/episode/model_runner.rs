//! Closed-loop episodes driven by a learned model (paper §V): every `infer_every` steps the
//! model reads both cameras, the proprio and the goal; for MuST the progress head gives ρ,
//! ProGSS picks the skill and that skill's head gives the next chunk; a single-head model
//! has no selector. The plugins' success tests only score the episode; they never steer it.

use backbone::{Model, Normalization, Observation, PolicyKind, tokenize};
use serde::Serialize;
use skill_api::{Action, CellView, Pose};
use tch::{Kind, Tensor};

use super::ensemble::ChunkBuffer;
use super::record::{FinalObject, Outcome, from_tool_frame, proprio};
use super::runner::EpisodeSpec;
use super::score::Scorer;
use super::stop::Stop;
use crate::cell::{self, Camera, Cell, EpisodeCameras, Image};
use crate::plugins::Plugin;
use crate::progss::Selector;
use crate::task::instruction;

/// A model bound to a task's sequence.
pub struct ModelPolicy<'a> {
    pub model: &'a Model,
    pub normalization: &'a Normalization,
    /// Per sequence position: the head to run (MuST) and the progress column.
    pub heads: Vec<usize>,
    pub progress_columns: Vec<usize>,
    /// ProGSS with the task's thresholds, as it stands before an episode (each episode runs
    /// a fresh copy).
    pub selector: Selector,
    pub infer_every: usize,
    /// Temporal ensembling of overlapping chunks (see [`ChunkBuffer`]): the decay per step of
    /// an older prediction's weight, or `None` to run the newest chunk alone.
    pub ensemble: Option<f32>,
}

/// One inference of an episode, for the report and the progress plots.
#[derive(Clone, Debug, Serialize, serde::Deserialize, PartialEq)]
pub struct Inference {
    pub step: u64,
    /// The skill ProGSS chose (`None` for a single-head model, or when all were done).
    pub chosen: Option<String>,
    /// Its segment, for a skill of several segments when the model knows their bounds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment: Option<String>,
    /// ρ per skill of the sequence (empty for a single-head model).
    pub progress: Vec<f32>,
    /// Tool position when the model looked, and the chunk's first target and suction.
    pub tool: [f32; 3],
    pub target: [f32; 3],
    pub suction: i8,
}

/// What the model saw and chose at one inference (for tracing and the report's
/// animations; the model itself never sees `view`).
pub struct Seen<'a> {
    pub view: &'a CellView,
    pub inference: &'a Inference,
    pub pick: &'a Image,
    pub pack: &'a Image,
}

/// One inference's result: the head that ran, its chunk, the log entry and the images.
struct Inferred {
    head: usize,
    actions: Vec<Action>,
    inference: Inference,
    pick: Image,
    pack: Image,
}

fn image_tensor(img: &Image) -> Tensor {
    Tensor::from_slice(&img.data).view([1, 2, cell::HEIGHT as i64, cell::WIDTH as i64])
}

/// The action of one normalised chunk row predicted with the tool at `tool`.
fn decode(row: &[f32], norm: &Normalization, tool: &Pose) -> Action {
    let rel: Vec<f32> = row
        .iter()
        .enumerate()
        .map(|(d, v)| v * norm.action_std[d] + norm.action_mean[d])
        .collect();
    from_tool_frame(&rel, tool)
}

impl ModelPolicy<'_> {
    /// Infer once: the head that ran, its whole chunk of actions, and what was chosen. A
    /// chunk or ρ that is not finite (a model that diverged) fails the episode, named.
    fn infer(
        &self,
        cell: &Cell,
        cameras: &EpisodeCameras,
        sequence: &[&Plugin],
        selector: &mut Selector,
    ) -> Result<Inferred, String> {
        let view = cell.view();
        let g = cell.geometry();
        let cfg = &self.model.config;
        // What the cameras see, then what the policy makes of it.
        let look = |camera, tote| {
            let mut img = cell::render(cell, tote);
            cameras.apply(camera, view.step, &mut img);
            crate::perception::clean(&mut img);
            img
        };
        let (pick, pack) = (
            look(Camera::Pick, &g.pick_tote),
            look(Camera::Pack, &g.pack_tote),
        );
        let obs = Observation {
            pick: image_tensor(&pick),
            pack: image_tensor(&pack),
            proprio: Tensor::from_slice(&self.normalization.proprio(&proprio(&view)))
                .view([1, cfg.proprio_dim]),
            goal: Tensor::from_slice(&tokenize(&instruction(view.goal), cfg.goal_tokens as usize))
                .view([1, cfg.goal_tokens]),
        }
        .to_device(self.model.device());
        let out = tch::no_grad(|| self.model.forward_all(&obs));
        let (head, chosen, segment, rho) = match (self.model.kind, &out.progress) {
            (PolicyKind::Must, Some(p)) => {
                let all: Vec<f32> =
                    Vec::<f32>::try_from(&p.get(0).to_kind(Kind::Float)).unwrap_or_default();
                let rho: Vec<f32> = self.progress_columns.iter().map(|&c| all[c]).collect();
                if let Some(bad) = rho.iter().find(|r| !r.is_finite()) {
                    return Err(format!(
                        "the model's progress estimate is {bad} at step {}",
                        view.step
                    ));
                }
                let k = selector.select(&rho);
                let segment = k.and_then(|k| {
                    let j = selector.segment(k, rho[k])?;
                    Some(sequence[k].descriptor.segments.get(j)?.to_string())
                });
                // All done: keep running the last skill's head, which backs away.
                let k_run = k.unwrap_or(self.heads.len() - 1);
                (
                    self.heads[k_run],
                    k.map(|k| sequence[k].name().to_string()),
                    segment,
                    rho,
                )
            }
            _ => (0, None, None, Vec::new()),
        };
        let chunk = out.chunks[head].get(0).to_kind(Kind::Float);
        let rows: Vec<f32> = Vec::<f32>::try_from(&chunk.flatten(0, -1)).unwrap_or_default();
        if let Some(bad) = rows.iter().find(|r| !r.is_finite()) {
            return Err(format!(
                "the model's action chunk holds {bad} at step {}",
                view.step
            ));
        }
        let a = cfg.action_dim as usize;
        let actions: Vec<Action> = rows
            .chunks(a)
            .map(|r| decode(r, self.normalization, &view.tool.pose))
            .collect();
        let inference = Inference {
            step: view.step,
            chosen,
            segment,
            progress: rho,
            tool: view.tool.pose.pos,
            target: actions[0].target.pos,
            suction: actions[0].suction,
        };
        Ok(Inferred {
            head,
            actions,
            inference,
            pick,
            pack,
        })
    }
}

/// Run one episode under the model, scored as every episode is (`score.rs`).
pub fn run_model(
    sequence: &[&Plugin],
    policy: &ModelPolicy,
    spec: &EpisodeSpec,
) -> (Outcome, Vec<Inference>) {
    run_model_observed(sequence, policy, spec, |_| {})
}

/// [`run_model`], calling `observe` with the cell's state at every inference (for tracing a
/// rollout; the model never sees it).
pub fn run_model_observed(
    sequence: &[&Plugin],
    policy: &ModelPolicy,
    spec: &EpisodeSpec,
    mut observe: impl FnMut(&Seen),
) -> (Outcome, Vec<Inference>) {
    let mut out = Outcome::start(spec.seed, &spec.object.name, spec.goal, sequence);
    let mut log = Vec::new();
    if let Err(stop) = drive(sequence, policy, spec, &mut out, &mut log, &mut observe) {
        stop.record(&mut out);
    }
    (out, log)
}

fn drive(
    sequence: &[&Plugin],
    policy: &ModelPolicy,
    spec: &EpisodeSpec,
    out: &mut Outcome,
    log: &mut Vec<Inference>,
    observe: &mut dyn FnMut(&Seen),
) -> Result<(), Stop> {
    let (skills, mut cell) = super::runner::start(sequence, spec)?;
    let n = skills.len();
    let mut skills = skills;
    let mut scorer = Scorer::from_stage(0, cell.steps());
    let cameras = spec.cameras();
    let mut chunks = ChunkBuffer::new(policy.ensemble);
    let mut selector = policy.selector.clone();
    let mut last_inference: Option<u64> = None;
    // Where the object ends is read once the loop is left, whichever way it is left.
    let mut run = || -> Result<(), Stop> {
        loop {
            let view = cell.view();
            let stage = scorer.update(&view, &mut skills, out)?;
            if stage == n
                && scorer
                    .hold(&view, &mut skills[n - 1], spec.hold_steps, out)
                    ?
            {
                return Ok(());
            }
            if view.step >= spec.step_limit {
                let at = if stage < n {
                    format!("in `{}`", sequence[stage].name())
                } else {
                    "holding the goal".into()
                };
                return Err(Stop::Failed(format!(
                    "the episode ran out of its {} steps {at}",
                    spec.step_limit
                )));
            }
            let step = view.step;
            if last_inference.is_none_or(|t| step - t >= policy.infer_every as u64) {
                let i = policy.infer(&cell, &cameras, sequence, &mut selector)?;
                chunks.push(step, i.head, i.actions);
                observe(&Seen {
                    view: &view,
                    inference: &i.inference,
                    pick: &i.pick,
                    pack: &i.pack,
                });
                log.push(i.inference);
                last_inference = Some(step);
            }
            let action = chunks
                .action(step)
                .expect("a chunk is at least `infer_every` long");
            cell.step(&action);
            out.total_steps = cell.steps();
            if let Some(f) = cell.fault() {
                return Err(Stop::Failed(f.to_string()));
            }
        }
    };
    let result = run();
    out.final_object = Some(FinalObject::of(&cell.view()));
    result
}
