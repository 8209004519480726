//! Closed-loop episodes driven by a learned model (paper §V): every `infer_every` steps the
//! model reads both cameras, the proprio and the goal; for MuST the progress head gives ρ,
//! ProGSS picks the skill and that skill's head gives the next chunk; a single-head model
//! has no selector. The plugins' success tests only score the episode; they never steer it.

use skill_api::{CellView, Corner, ToolView};

use super::approach::GuardedChunks;
use super::disturb::Disturber;
use super::ensemble::ChunkBuffer;
use super::model_policy::{Inference, Inferred, ModelPolicy};
use super::record::{FinalObject, Outcome};
use super::runner::EpisodeSpec;
use super::score::Scorer;
use super::stop::Stop;
use super::trajectory::Trajectory;
use super::watchdog::Watchdog;
use crate::cell::{self, Camera, Cell, EpisodeCameras, Image};
use crate::plugins::{Plugin, SkillHandle};
use crate::progss::Selector;
use crate::task::GoalMode;

/// What the model saw and chose at one inference (for tracing and the report's
/// animations; the model itself never sees `view`).
pub struct Seen<'a> {
    pub view: &'a CellView,
    pub inference: &'a Inference,
    pub pick: &'a Image,
    pub pack: &'a Image,
    /// What the world did to the episode so far (`eval --disturb`).
    pub disturbed: Option<&'a super::Disturbed>,
}

/// How an episode runs its closed loop, whatever computes its inferences (the model in
/// this process, or a policy server, `eval --policy remote`).
#[derive(Clone, Debug)]
pub struct LoopSetup {
    pub infer_every: usize,
    pub ensemble: Option<f32>,
    pub goal_mode: GoalMode,
    /// ProGSS as it stands before an episode, where the selector runs in this process
    /// (`None`: the server keeps it).
    pub selector: Option<Selector>,
    /// Each inference gives the rest of a skill as waypoints, each held at most this many
    /// steps, run to its end before the next look (`eval --control open-loop`), instead of
    /// `infer_every` steps of a chunk.
    pub open_loop: Option<usize>,
    /// Closed loop, MuST: rewind the tool to where the chosen skill was taken over when ρ
    /// has not risen for this many steps ([`Watchdog`]); `None`: never.
    pub rewind_after: Option<u64>,
}

/// What the cameras and the arm report at one look, before the policy reads it: both
/// tote images as the cameras give them (noise included, not cleaned), the tool's state.
#[derive(Clone, Debug)]
pub(crate) struct Sight {
    pub step: u64,
    pub tool: ToolView,
    pub pick: Image,
    pub pack: Image,
}

impl Sight {
    /// What the cameras see in `cell` now, through `cameras`.
    pub fn of(cell: &Cell, cameras: &EpisodeCameras) -> Sight {
        let view = cell.view();
        let g = cell.geometry();
        let look = |camera, tote| {
            let mut img = cell::render(cell, tote);
            cameras.apply(camera, view.step, &mut img);
            img
        };
        Sight {
            step: view.step,
            tool: view.tool,
            pick: look(Camera::Pick, &g.pick_tote),
            pack: look(Camera::Pack, &g.pack_tote),
        }
    }
}

/// An episode under the model, stepped by its caller: [`advance`](ModelEpisode::advance)
/// runs the cell until the next inference falls due, the caller has the policy
/// [`decide`](ModelPolicy::decide) (for one episode or for many at once), and
/// [`infer`](ModelEpisode::infer) hands it its choice and chunk.
pub(crate) struct ModelEpisode<'s> {
    sequence: &'s [&'s Plugin],
    infer_every: usize,
    open_loop: Option<usize>,
    rewind_after: Option<u64>,
    /// The sequence's skill names, as ProGSS's choices name them.
    names: Vec<String>,
    spec: &'s EpisodeSpec<'s>,
    skills: Vec<crate::plugins::SkillHandle>,
    cell: Cell,
    scorer: Scorer,
    cameras: EpisodeCameras,
    /// The goal image the model is shown (rendered once: the goal does not move).
    goal_image: Option<Image>,
    chunks: ChunkBuffer,
    watchdog: Watchdog,
    /// The chunk's clock, held while its suction approach has not gripped.
    guarded: GuardedChunks,
    /// The trajectory being run, open loop.
    trajectory: Option<Trajectory>,
    /// ProGSS, where it runs in this process (see [`LoopSetup::selector`]).
    selector: Option<Selector>,
    /// The control step of the next look (`None`: at once).
    next_look: Option<u64>,
    /// What the world does to the episode (`eval --disturb`), between the model's looks.
    disturber: Disturber,
    /// A task of several sequences: the tool has touched the object, which fixes the
    /// ordering the episode is scored in (see `follow_ordering`).
    ordering_fixed: bool,
    pub out: Outcome,
    pub log: Vec<Inference>,
}

/// Where an episode stands after [`ModelEpisode::advance`].
pub(crate) enum Tick {
    /// The model must look now.
    Infer,
    /// The episode is over: completed, or failed for the reason given.
    Done(Result<(), Stop>),
}

impl<'s> ModelEpisode<'s> {
    /// A fresh episode, or its outcome when it could not start (a plugin failed).
    pub fn start(
        sequence: &'s [&'s Plugin],
        setup: &LoopSetup,
        spec: &'s EpisodeSpec<'s>,
    ) -> Result<ModelEpisode<'s>, Box<Outcome>> {
        let mut out = Outcome::start(spec.seed, &spec.object.name, spec.goal, sequence);
        let mut disturber = Disturber::new(spec.disturbance, sequence);
        let started = super::runner::start(sequence, spec, &mut disturber);
        out.disturbance = disturber.record.clone();
        let (skills, cell) = match started {
            Ok(started) => started,
            Err(f) => {
                Stop::Plugin(f).record(&mut out);
                return Err(Box::new(out));
            }
        };
        // A task of several sequences is scored in the ordering ProGSS follows, which it
        // has not chosen yet (see `follow_ordering`): its first until then.
        let scorer = match &spec.region {
            Some(region) => {
                out.start = Some(super::TakenStart {
                    region: region.region.clone(),
                    ordering: Vec::new(),
                });
                Scorer::ordered(region.sequences[0].clone(), cell.steps())
            }
            None => Scorer::from_stage(0, cell.steps()),
        };
        let goal_image =
            (setup.goal_mode == GoalMode::Image).then(|| cell::goal_image(&cell, spec.goal));
        Ok(ModelEpisode {
            sequence,
            infer_every: setup.infer_every,
            open_loop: setup.open_loop,
            rewind_after: setup.rewind_after,
            names: sequence.iter().map(|p| p.name().to_string()).collect(),
            spec,
            skills,
            cell,
            scorer,
            cameras: spec.cameras(),
            goal_image,
            chunks: ChunkBuffer::new(setup.ensemble),
            watchdog: Watchdog::default(),
            guarded: GuardedChunks::default(),
            trajectory: None,
            selector: setup.selector.clone(),
            next_look: None,
            disturber,
            ordering_fixed: false,
            out,
            log: Vec::new(),
        })
    }

    /// Score and step the cell until an inference falls due or the episode ends. A
    /// disturbance falls between the model's looks, so that the look after it sees it.
    pub fn advance(&mut self) -> Tick {
        match self.run_until_inference() {
            Ok(true) => match self.disturber.disturb(
                &mut self.cell,
                &mut self.skills,
                self.spec,
                &mut self.scorer,
                &mut self.out,
            ) {
                Ok(_) => Tick::Infer,
                Err(f) => Tick::Done(Err(Stop::Plugin(f))),
            },
            Ok(false) => Tick::Done(Ok(())),
            Err(stop) => Tick::Done(Err(stop)),
        }
    }

    /// Whether the model looks at `step`.
    fn inference_due(&self, step: u64) -> bool {
        // A trajectory is run only open loop, and to its end.
        match &self.trajectory {
            Some(t) => t.done(),
            None => self.next_look.is_none_or(|t| step >= t),
        }
    }

    /// `Ok(true)`: an inference is due; `Ok(false)`: the task is complete.
    ///
    /// Nothing the model does depends on the skills' tests, and while no skill acts its
    /// tests read the view alone: so the cell is stepped first through every step up to
    /// the next inference (the chunk already holds their actions), and their views are
    /// then scored in order, each skill's tests of them asked in one exchange (one a chunk
    /// rather than one a step, for a skill in its own process). An episode that ends on
    /// one of those views ends there, as scoring step by step would have it; the steps the
    /// cell ran past it are not counted.
    fn run_until_inference(&mut self) -> Result<bool, Stop> {
        let mut views = vec![self.cell.view()];
        let mut fault = None;
        loop {
            let step = views.last().expect("one view").step;
            if step >= self.spec.step_limit || self.inference_due(step) {
                break;
            }
            self.disturber
                .between_steps(&mut self.cell, self.scorer.stage());
            if let Err(stop) = self.act() {
                fault = Some(stop);
                break;
            }
            views.push(self.cell.view());
        }
        let n = self.skills.len();
        // The skills not yet done, or the last one while the goal is held (its test is read
        // at every view of the hold window).
        // (Every skill's, for a task of several sequences: the scorer's order is not the
        // skills' own.)
        let from = match self.spec.region {
            Some(_) => 0,
            None => self.scorer.stage().min(n - 1),
        };
        SkillHandle::prefetch_tests_many_of(&mut self.skills[from..], &views);
        // The scorer's order changes only at a look, so its finishing tests hold for these.
        let finish = self.scorer.finishing(self.spec.finish, n);
        for view in &views {
            self.ordering_fixed |= view.tool.in_contact;
            let ended = |out: &mut Outcome| {
                out.total_steps = view.step;
                out.final_object = Some(FinalObject::of(view));
            };
            let scored = self
                .scorer
                .update(view, &mut self.skills, &mut self.out)
                .and_then(|stage| {
                    let held = stage == n
                        && self.scorer.hold(
                            view,
                            &mut self.skills,
                            &finish,
                            self.spec.hold_steps,
                            &mut self.out,
                        )?;
                    Ok((stage, held))
                });
            let stage = match scored {
                Ok((_, true)) => {
                    ended(&mut self.out);
                    return Ok(false);
                }
                Ok((stage, false)) => stage,
                Err(f) => {
                    ended(&mut self.out);
                    return Err(Stop::Plugin(f));
                }
            };
            if view.step >= self.spec.step_limit {
                let at = if stage < n {
                    format!("in `{}`", self.sequence[self.scorer.position(stage)].name())
                } else {
                    "holding the goal".into()
                };
                return Err(Stop::Failed(format!(
                    "the episode ran out of its {} steps {at}",
                    self.spec.step_limit
                )));
            }
            if self.inference_due(view.step) {
                return Ok(true);
            }
        }
        // Every view was scored and none ended the episode: the cell failed in the step
        // after the last one.
        Err(fault.expect("the steps stopped short of an inference only on a fault"))
    }

    /// Run this step's action of the chunks.
    fn act(&mut self) -> Result<(), Stop> {
        let step = self.cell.steps();
        let action = match &mut self.trajectory {
            Some(t) => {
                let tool = self.cell.view().tool;
                t.action(&tool)
                    .or_else(|| t.last().copied())
                    .expect("a trajectory has a waypoint")
            }
            None => {
                let tool = self.cell.view().tool;
                self.guarded
                    .action(&mut self.chunks, step, &tool)
                    .expect("a chunk is at least `infer_every` long")
            }
        };
        self.cell.step(&action);
        self.out.total_steps = self.cell.steps();
        if let Some(f) = self.cell.fault() {
            return Err(Stop::Failed(f.to_string()));
        }
        Ok(())
    }

    /// What the cameras and the arm report now (when [`advance`](Self::advance) said to
    /// infer).
    pub fn sight(&self) -> Sight {
        Sight::of(&self.cell, &self.cameras)
    }

    /// The goal image the policy is shown, when the goal is given as one.
    pub fn goal_image(&self) -> Option<&Image> {
        self.goal_image.as_ref()
    }

    /// The goal corner.
    pub fn goal(&self) -> Corner {
        self.spec.goal
    }

    /// The task's skills.
    pub fn sequence(&self) -> &'s [&'s Plugin] {
        self.sequence
    }

    /// ProGSS, where it runs in this process (`None` where a server keeps it).
    pub fn selector_mut(&mut self) -> Option<&mut Selector> {
        self.selector.as_mut()
    }

    /// Take the inference decided for [`sight`](Self::sight) (or why the episode ends),
    /// run its chunk's first action, and go on to the next inference or the end.
    pub fn infer(
        &mut self,
        decided: Result<Inferred, Stop>,
        observe: &mut dyn FnMut(&Seen),
    ) -> Tick {
        let i = match decided {
            Ok(i) => i,
            Err(stop) => return Tick::Done(Err(stop)),
        };
        // The cell has not stepped since the look.
        let view = self.cell.view();
        if let Some(name) = &i.inference.chosen
            && self.out.handovers.iter().all(|h| &h.skill != name)
        {
            let object = &self.spec.object.name;
            self.out
                .handovers
                .push(super::Handover::of(name, &view, object));
        }
        self.follow_ordering(i.inference.chosen.as_deref());
        // The watchdog reads every look, the all-done ones included (they clear its window).
        let rewind = self.watch(&i.inference, &view.tool);
        // Open loop, the trajectory runs to its end; closed loop, `infer_every` steps of
        // the chunk.
        match (rewind, self.open_loop) {
            // Stuck: back to where the skill was taken over, and look again there with no
            // chunk of the stuck ones left.
            (Some(rewind), _) => {
                self.trajectory = Some(rewind);
                self.chunks.clear();
            }
            // ProGSS finds every skill done: the cup off, the tool waits clear of the
            // object until the next look.
            (None, Some(_)) if i.inference.chosen.is_none() && !i.inference.progress.is_empty() => {
                let previous = self.trajectory.as_ref();
                self.trajectory = Some(Trajectory::retreat(previous, &view.tool, self.infer_every));
            }
            (None, Some(hold)) => self.trajectory = Some(Trajectory::of_skill(i.actions, hold)),
            (None, None) => {
                self.trajectory = None;
                self.chunks.push(view.step, i.head, i.actions);
                self.guarded.restart();
            }
        }
        observe(&Seen {
            view: &view,
            inference: &i.inference,
            pick: &i.pick,
            pack: &i.pack,
            disturbed: self.out.disturbance.as_ref().filter(|d| d.step.is_some()),
        });
        self.log.push(i.inference);
        self.next_look = Some(view.step + self.infer_every as u64);
        if let Err(stop) = self.act() {
            return Tick::Done(Err(stop));
        }
        self.advance()
    }

    /// The stall watchdog's reading of a look: the rewind to run instead of the look's
    /// chunk or trajectory, when the tool is lost.
    fn watch(&mut self, inference: &Inference, tool: &ToolView) -> Option<Trajectory> {
        let rewind = self
            .watchdog
            .look(inference, &self.names, tool, self.rewind_after?)?;
        self.out.rewinds += 1;
        Some(rewind)
    }

    /// A task of several sequences: until the tool first touches the object, score the
    /// episode in the region's ordering that begins with the skill ProGSS chose (the first
    /// such, where two begin alike). The skill acting when the object is first touched is
    /// the one the episode began its task with: a learned skill may hand over before its
    /// own test holds, so the first skill done is not always the first that ran. This
    /// reads only the choice, so it would score a served model's episodes as local ones.
    fn follow_ordering(&mut self, chosen: Option<&str>) {
        let (Some(region), Some(name)) = (&self.spec.region, chosen) else {
            return;
        };
        if self.ordering_fixed || self.scorer.stage() > 0 {
            return;
        }
        let Some(k) = self.sequence.iter().position(|p| p.name() == name) else {
            return;
        };
        if let Some(order) = region.sequences.iter().find(|o| o[0] == k) {
            self.scorer.set_order(order.clone());
            self.out.start = Some(super::TakenStart {
                region: region.region.clone(),
                ordering: order
                    .iter()
                    .map(|&k| self.sequence[k].name().to_string())
                    .collect(),
            });
        }
    }

    /// The episode's outcome and inferences, once it is over.
    pub fn finish(mut self, result: Result<(), Stop>) -> (Outcome, Vec<Inference>) {
        if let Err(stop) = result {
            stop.record(&mut self.out);
        }
        // Where the object ends is read however the episode ended (on a view scored ahead
        // of the cell, where the episode ended on that view).
        if self.out.final_object.is_none() {
            self.out.final_object = Some(FinalObject::of(&self.cell.view()));
        }
        (self.out, self.log)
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
    let mut episode = match ModelEpisode::start(sequence, &policy.setup(), spec) {
        Ok(e) => e,
        Err(out) => return (*out, Vec::new()),
    };
    let mut tick = episode.advance();
    loop {
        match tick {
            Tick::Done(result) => return episode.finish(result),
            Tick::Infer => {
                let look = policy.steering().look(&episode);
                let decided = policy.decide([&mut episode], vec![look]).remove(0);
                tick = episode.infer(decided, &mut observe);
            }
        }
    }
}
