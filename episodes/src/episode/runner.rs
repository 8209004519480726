//! Closed-loop episodes with the plugins' scripted experts, skills switched by their
//! success tests (paper §V): a failed skill fails all later ones; the task is done when every
//! skill is and the object then stays at the goal for the hold window.

use skill_api::{Corner, ObjectSpec};

use super::disturb::{Disturbance, Disturber};
use super::perturb::{Perturbation, Perturber};
use super::record::{Outcome, Recording, StepRecord, action_vector, proprio};
use super::redo;
use super::score::Scorer;
use super::stop::Stop;
use crate::cell::{self, Camera, CameraNoise, Cell, EpisodeCameras};
use crate::plugins::{Plugin, PluginFault, SkillHandle};

/// What fixes an episode.
#[derive(Clone, Debug)]
pub struct EpisodeSpec<'a> {
    pub seed: u64,
    pub object: &'a ObjectSpec,
    pub goal: Corner,
    /// Control steps the whole episode may take.
    pub step_limit: u64,
    /// Steps the final skill's success must hold.
    pub hold_steps: u64,
    /// Render the cameras every this many steps when recording.
    pub obs_stride: u64,
    /// Perturbations of the experts' actions (recorded episodes only).
    pub perturbation: Perturbation,
    /// Chance that a completed recorded episode is followed by a world change and a redo of
    /// its last skill, recorded as [`Recording::redo`] (see `redo`).
    pub redo: f32,
    /// What the tote cameras do to their images (recorded and observed alike).
    pub camera: CameraNoise,
    /// A fixed start (a recorded hand-over) in place of the first skill's sampled scene.
    pub scene: Option<skill_api::SceneSpec>,
    /// What the world does to the episode (`eval --disturb`), if anything.
    pub disturbance: Option<Disturbance>,
    /// The task's finishing tests (positions into its skills; empty: the last skill of
    /// the order that runs).
    pub finish: &'a [usize],
    /// For a task of several sequences: the start region drawn and its orderings.
    pub region: Option<super::RegionStart>,
}

impl EpisodeSpec<'_> {
    /// The episode's cameras, their per-episode draws fixed by its seed.
    pub fn cameras(&self) -> EpisodeCameras {
        EpisodeCameras::new(self.camera, self.seed)
    }
}

fn record_step(rec: &mut Recording, cell: &Cell, spec: &EpisodeSpec, step: StepRecord) {
    // Counted from the recording's start, which is not the cell's for a redo.
    if (rec.steps.len() as u64).is_multiple_of(spec.obs_stride) {
        let g = cell.geometry();
        let cameras = spec.cameras();
        for (camera, tote, images) in [
            (Camera::Pick, &g.pick_tote, &mut rec.pick_images),
            (Camera::Pack, &g.pack_tote, &mut rec.pack_images),
        ] {
            let mut img = cell::render(cell, tote);
            cameras.apply(camera, cell.steps(), &mut img);
            images.push(img);
        }
    }
    rec.steps.push(step);
}

/// Run one expert episode over `sequence` (plugins in task order).
pub fn run_expert(
    sequence: &[&Plugin],
    spec: &EpisodeSpec,
    rec: Option<&mut Recording>,
) -> Outcome {
    let mut outcome = Outcome::start(spec.seed, &spec.object.name, spec.goal, sequence);
    if let Err(stop) = drive(sequence, spec, &mut outcome, rec) {
        stop.record(&mut outcome);
    }
    outcome
}

fn drive(
    sequence: &[&Plugin],
    spec: &EpisodeSpec,
    out: &mut Outcome,
    mut rec: Option<&mut Recording>,
) -> Result<(), Stop> {
    let mut disturber = Disturber::new(spec.disturbance, sequence);
    let (mut skills, mut cell) = start(sequence, spec, &mut disturber)?;
    out.disturbance = disturber.record.clone();
    if let Some(r) = rec.as_deref_mut() {
        r.goal_image = Some(cell::goal_image(&cell, spec.goal));
    }
    let mut perturber = Perturber::new(spec.perturbation, spec.seed);
    let n = skills.len();
    let mut scorer = match &spec.region {
        Some(region) => {
            let order = region.expert_order();
            out.start = Some(super::TakenStart {
                region: region.region.clone(),
                ordering: order
                    .iter()
                    .map(|&k| sequence[k].name().to_string())
                    .collect(),
            });
            if let Some(r) = rec.as_deref_mut() {
                r.ordering = Some(order.iter().map(|&k| k as u16).collect());
            }
            Scorer::ordered(order.to_vec(), cell.steps())
        }
        None => Scorer::from_stage(0, cell.steps()),
    };
    // Each skill's expert in turn, from where the scorer says the task stands (which a
    // disturbance may send back).
    loop {
        while scorer.stage() < n {
            let stage = scorer.stage();
            let k = scorer.position(stage);
            if out.handovers.iter().all(|h| h.skill != sequence[k].name()) {
                out.handovers.push(super::Handover::of(
                    sequence[k].name(),
                    &cell.view(),
                    &spec.object.name,
                ));
            }
            let mut run = SkillRun {
                k,
                stage,
                limit: sequence[k].descriptor.step_limit as u64,
                spec,
                perturber: &mut perturber,
                rec: rec.as_deref_mut(),
                disturber: Some(&mut disturber),
            };
            run.until_done(&mut cell, &mut skills, &mut scorer, out)?;
        }
        if hold(
            &mut cell,
            &mut skills,
            &mut scorer,
            spec,
            out,
            Some(&mut disturber),
        )? {
            break;
        }
        if let Some(r) = rec.as_deref_mut() {
            r.restart();
        }
    }
    if let Some(r) = rec
        && spec.redo > 0.0
    {
        r.redo = redo::world_change(&mut cell, &mut skills, sequence, spec).map(Box::new);
    }
    Ok(())
}

/// The start of an episode, whoever drives it: a fresh instance of each skill, told the
/// episode's context, and the cell in the first skill's seeded scene.
pub(super) fn start(
    sequence: &[&Plugin],
    spec: &EpisodeSpec,
    disturber: &mut Disturber,
) -> Result<(Vec<SkillHandle>, Cell), PluginFault> {
    let mut skills = crate::plugins::instantiate_all(sequence)?;
    let context = skill_api::Context {
        object_mass: spec.object.mass,
        object_friction: spec.object.friction,
    };
    for skill in &mut skills {
        skill.set_context(&context)?;
    }
    let scene = match (spec.scene, &spec.region) {
        (Some(scene), _) => scene,
        (None, Some(region)) => region.scene(
            &mut skills,
            spec.seed,
            spec.object,
            &cell::geometry(),
            spec.goal,
        )?,
        (None, None) => {
            skills[0].sample_scene(spec.seed, spec.object, &cell::geometry(), spec.goal)?
        }
    };
    let scene = disturber.start_scene(&mut skills, sequence, spec, scene)?;
    let cell = Cell::new(spec.object, &scene);
    Ok((skills, cell))
}

/// One skill driven by its expert until the scorer counts it done.
pub(super) struct SkillRun<'a, 'r> {
    /// Position of the skill in the task's skills.
    pub k: usize,
    /// Its index in the order the skills are scored in (`k` for a task of one sequence).
    pub stage: usize,
    /// Steps the skill may take.
    pub limit: u64,
    pub spec: &'a EpisodeSpec<'a>,
    pub perturber: &'a mut Perturber,
    pub rec: Option<&'r mut Recording>,
    /// What the world does meanwhile (`eval --disturb`).
    pub disturber: Option<&'r mut Disturber>,
}

impl SkillRun<'_, '_> {
    /// Reset the skill's expert on the cell as it is, then act until the scorer counts the
    /// skill done (or a disturbance sends scoring back to an earlier skill), recording
    /// every step when recording. `out`'s entry for this skill tracks how it went.
    pub fn until_done(
        &mut self,
        cell: &mut Cell,
        skills: &mut [SkillHandle],
        scorer: &mut Scorer,
        out: &mut Outcome,
    ) -> Result<(), Stop> {
        let (k, stage, limit, spec) = (self.k, self.stage, self.limit, self.spec);
        skills[k].reset(&cell.view())?;
        let mut taken = 0u64;
        loop {
            if let Some(d) = self.disturber.as_deref_mut()
                && d.disturb(cell, skills, spec, scorer, out)?
            {
                if let Some(r) = self.rec.as_deref_mut() {
                    r.restart();
                }
                // Scoring went back to this skill or an earlier one: the driver takes it up
                // again, its expert reset on the cell as the disturbance left it.
                if scorer.stage() <= stage {
                    return Ok(());
                }
            }
            let view = cell.view();
            // The step's one exchange with an isolated skill: it acts unless its own test
            // holds. Should a later skill's test hold instead, this skill is not called again.
            if taken < limit && cell.steps() < spec.step_limit {
                skills[k].prefetch_act(&view, true);
            }
            if scorer.update(&view, skills, out)? > stage {
                return Ok(());
            }
            if taken >= limit {
                return Err(Stop::Failed(format!(
                    "skill `{}` did not succeed within its {limit} steps",
                    out.skills[k].name
                )));
            }
            if cell.steps() >= spec.step_limit {
                return Err(Stop::Failed(format!(
                    "the episode ran out of its {} steps in `{}`",
                    spec.step_limit, out.skills[k].name
                )));
            }
            let step = skills[k].act(&view)?;
            let (action, perturbed) = self.perturber.apply(&step.action);
            cell.step(&action);
            taken += 1;
            out.skills[k].steps = taken;
            out.total_steps = cell.steps();
            if let Some(r) = self.rec.as_deref_mut() {
                let pose = view.object.pose;
                let record = StepRecord {
                    proprio: proprio(&view),
                    // The commanded pose, not the expert's far waypoint: a chunk of these is
                    // the tool's actual path, which a policy can replay open-loop. Suction
                    // likewise as the level it is at (+1 on, -1 off), not the command.
                    action: action_vector(&skill_api::Action {
                        target: cell.last_command(),
                        suction: if cell.suction_on() { 1 } else { -1 },
                    }),
                    skill: k as u16,
                    segment: step.segment as u16,
                    contact: cell.in_contact(),
                    perturbed,
                    object_pose: [
                        pose.pos[0],
                        pose.pos[1],
                        pose.pos[2],
                        pose.rot[0],
                        pose.rot[1],
                        pose.rot[2],
                        pose.rot[3],
                    ],
                };
                record_step(r, cell, spec, record);
            }
            if let Some(f) = cell.fault() {
                return Err(Stop::Failed(format!(
                    "{} during `{}`",
                    f, out.skills[k].name
                )));
            }
        }
    }
}

/// After the last skill: keep its expert acting (it backs away) until the scorer's hold
/// window is complete (`true`), or a disturbance sends scoring back (`false`).
pub(super) fn hold(
    cell: &mut Cell,
    skills: &mut [SkillHandle],
    scorer: &mut Scorer,
    spec: &EpisodeSpec,
    out: &mut Outcome,
    mut disturber: Option<&mut Disturber>,
) -> Result<bool, Stop> {
    let n = skills.len();
    let last = scorer.position(n - 1);
    let finish = scorer.finishing(spec.finish, n);
    loop {
        if let Some(d) = disturber.as_deref_mut()
            && d.disturb(cell, skills, spec, scorer, out)?
            && scorer.stage() < n
        {
            return Ok(false);
        }
        let view = cell.view();
        // It acts unless this step completes the hold, which only the tests holding can.
        skills[last].prefetch_act(&view, scorer.completes_on_success(spec.hold_steps));
        if scorer.hold(&view, skills, &finish, spec.hold_steps, out)? {
            return Ok(true);
        }
        if cell.steps() >= spec.step_limit {
            return Err(Stop::Failed(format!(
                "the object did not stay at the goal for {} steps",
                spec.hold_steps
            )));
        }
        let step = skills[last].act(&view)?;
        cell.step(&step.action);
        out.total_steps = cell.steps();
        if let Some(f) = cell.fault() {
            return Err(Stop::Failed(f.to_string()));
        }
    }
}
