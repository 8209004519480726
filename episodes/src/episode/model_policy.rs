//! A model bound to a task's sequence, and its forward passes: the backbone and ρ over the
//! looks of one or several episodes (or a server's sessions), ProGSS's choice for each, and
//! the chosen heads' chunks in world coordinates.

use engine::native::Row;
use engine::{Normalization, PolicyKind, tokenize};
use serde::Serialize;
use skill_api::{Action, Corner, Pose};

use super::loaded_model::{LoadedModel, Net};
use super::model_runner::{LoopSetup, ModelEpisode, Sight};
use super::record::{from_tool_frame, proprio_of};
use super::stop::Stop;
use crate::cell::Image;
use crate::plugins::Plugin;
use crate::progss::Selector;
use crate::task::{GoalMode, instruction};

/// A model bound to a task's sequence.
pub struct ModelPolicy<'a> {
    pub model: &'a LoadedModel,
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
    /// How the goal is given to the model (an image only to a model with that path).
    pub goal_mode: GoalMode,
    /// Where the heads give whole skills: the most steps a waypoint is held (the episode
    /// then looks again only when the trajectory has run).
    pub open_loop: Option<usize>,
    /// Closed loop, MuST: the stall watchdog's window (see [`LoopSetup::rewind_after`]).
    pub rewind_after: Option<u64>,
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

/// One inference's result: the head that ran, its chunk in world coordinates, the log
/// entry and the images the model read (cleaned).
pub(crate) struct Inferred {
    pub head: usize,
    pub actions: Vec<Action>,
    pub inference: Inference,
    pub pick: Image,
    pub pack: Image,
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

/// The part of a [`ModelPolicy`] an episode steers by, without the model's tensors (which
/// stay on the thread that runs the forward pass): episodes can then step on any thread.
#[derive(Clone, Copy)]
pub(crate) struct Steering<'p> {
    normalization: &'p Normalization,
    kind: PolicyKind,
    heads: &'p [usize],
    progress_columns: &'p [usize],
    goal_tokens: usize,
    goal_mode: GoalMode,
    action_dim: usize,
}

/// The first half of a forward pass: the backbone's output tokens (which stay with the
/// thread that runs the model) and ρ as plain numbers, row-major `[B, N]` (MuST).
struct Trunk {
    tokens: Tokens,
    progress: Option<(Vec<f32>, usize)>,
}

/// The backbone's output tokens `[B, T, D]`, where the pass that made them keeps them.
enum Tokens {
    #[cfg(feature = "libtorch")]
    Libtorch(tch::Tensor),
    /// Row-major, `T·D` values a row.
    Native(Vec<f32>),
}

/// What ProGSS made of one row's ρ: the head to run and the log's view of the choice.
pub(crate) struct Choice {
    pub head: usize,
    chosen: Option<String>,
    segment: Option<String>,
    rho: Vec<f32>,
}

/// What one episode shows the model at an inference: both cameras' images (cleaned as the
/// policy cleans them), the normalised proprio and the instruction's tokens.
pub(crate) struct Look {
    step: u64,
    /// Where the tool was: the chunk is predicted relative to it.
    tool: Pose,
    pub pick: Image,
    pub pack: Image,
    pub(super) proprio: Vec<f32>,
    pub(super) goal: Vec<i64>,
    /// The goal image, when the goal is given as one.
    pub(super) goal_image: Option<Image>,
}

impl ModelPolicy<'_> {
    /// Give the goal as `mode`; a goal image only to a model with that path (`dir` names
    /// the model in the refusal).
    pub fn with_goal_mode(mut self, mode: GoalMode, dir: &std::path::Path) -> anyhow::Result<Self> {
        if mode == GoalMode::Image && !self.model.config.goal_image {
            anyhow::bail!(
                "{}: --goal-mode image: this model has no goal-image path (it was trained on instructions alone; retrain it with `must train`)",
                dir.display()
            );
        }
        self.goal_mode = mode;
        Ok(self)
    }

    /// The same for `task`: where it is demonstrated in several sequences, MuST's ProGSS
    /// follows the map of their progress trajectories the model keeps for it (Alg. 1); a
    /// single head has no selector and runs as it would.
    pub fn with_task(
        mut self,
        task: &crate::task::Task,
        dir: &std::path::Path,
    ) -> anyhow::Result<Self> {
        if task.starts.is_empty() || self.model.kind != PolicyKind::Must {
            return Ok(self);
        }
        let map = crate::progss::SequenceMap::load(dir, task)?;
        self.selector = self.selector.with_sequences(map);
        Ok(self)
    }

    /// How an episode under this policy runs its loop.
    pub(crate) fn setup(&self) -> LoopSetup {
        LoopSetup {
            infer_every: self.infer_every,
            ensemble: self.ensemble,
            goal_mode: self.goal_mode,
            selector: Some(self.selector.clone()),
            open_loop: self.open_loop,
            rewind_after: self.rewind_after,
        }
    }

    pub(crate) fn steering(&self) -> Steering<'_> {
        Steering {
            normalization: self.normalization,
            kind: self.model.kind,
            heads: &self.heads,
            progress_columns: &self.progress_columns,
            goal_tokens: self.model.config.goal_tokens as usize,
            goal_mode: self.goal_mode,
            action_dim: self.model.config.action_dim as usize,
        }
    }

    /// The backbone and ρ over the looks of several episodes (a batch of one row each); the
    /// chosen heads then run in [`forward_heads`](Self::forward_heads). Only the progress
    /// columns the task reads are computed.
    fn forward_trunk(&self, looks: &[&Look]) -> Trunk {
        let columns = self.progress_columns.iter().max().map_or(0, |c| c + 1);
        match &self.model.net {
            Net::Native(native) => {
                let rows: Vec<Row> = looks
                    .iter()
                    .map(|l| Row {
                        pick: &l.pick.data,
                        pack: &l.pack.data,
                        proprio: &l.proprio,
                        goal: &l.goal,
                        goal_image: l.goal_image.as_ref().map(|g| &g.data[..]),
                    })
                    .collect();
                let tokens = native.tokens_of(&rows);
                let progress = native.progress_of(&tokens, columns).map(|p| {
                    let w = p.len() / looks.len().max(1);
                    (p, w)
                });
                Trunk {
                    tokens: Tokens::Native(tokens),
                    progress,
                }
            }
            #[cfg(feature = "libtorch")]
            Net::Libtorch(model) => {
                let (tokens, progress) = super::libtorch_passes::trunk(model, looks, columns);
                Trunk {
                    tokens: Tokens::Libtorch(tokens),
                    progress,
                }
            }
        }
    }

    /// One model pass for episodes that look in the same tick (a batch of one row each):
    /// the backbone and ρ, ProGSS's choice for each episode, then one pass of each head some
    /// episode chose. Per episode, its inference (or why it ended).
    pub(crate) fn decide<'e, 's: 'e>(
        &self,
        episodes: impl IntoIterator<Item = &'e mut ModelEpisode<'s>>,
        looks: Vec<Look>,
    ) -> Vec<Result<Inferred, Stop>> {
        let mut sequence = None;
        let selectors: Vec<&mut Selector> = episodes
            .into_iter()
            .map(|e| {
                sequence = Some(e.sequence());
                e.selector_mut()
                    .expect("an episode under an in-process model has its selector")
            })
            .collect();
        let Some(sequence) = sequence else {
            return Vec::new();
        };
        self.decide_looks(sequence, selectors, looks)
            .into_iter()
            .map(|d| d.map_err(Stop::Failed))
            .collect()
    }

    /// [`decide`](Self::decide) for looks of `sequence` with their own selectors (one each,
    /// in row order): what an episode and a policy server's session both run. An error is
    /// a model that diverged (ρ or a chunk not finite), named.
    pub(crate) fn decide_looks(
        &self,
        sequence: &[&Plugin],
        selectors: Vec<&mut Selector>,
        looks: Vec<Look>,
    ) -> Vec<Result<Inferred, String>> {
        let trunk = self.forward_trunk(&looks.iter().collect::<Vec<_>>());
        let steering = self.steering();
        let choices: Vec<_> = selectors
            .into_iter()
            .zip(&looks)
            .enumerate()
            .map(|(row, (selector, look))| {
                steering.choose(look.step, &trunk.progress, row, sequence, selector)
            })
            .collect();
        let heads: Vec<_> = choices
            .iter()
            .map(|c| c.as_ref().ok().map(|c| c.head))
            .collect();
        let chunks = self.forward_heads(&trunk, &heads);
        looks
            .into_iter()
            .zip(choices)
            .zip(chunks)
            .map(|((look, choice), chunk)| steering.take(look, choice?, &chunk))
            .collect()
    }

    /// Each row's chosen head on its tokens (`None`: the row needs no chunk): per row, its
    /// normalised chunk `H·A` (empty where `None`). Rows that chose the same head share
    /// one pass of it; the heads no row chose do not run.
    fn forward_heads(&self, trunk: &Trunk, heads: &[Option<usize>]) -> Vec<Vec<f32>> {
        match (&trunk.tokens, &self.model.net) {
            (Tokens::Native(tokens), Net::Native(native)) => {
                let len = native.sample_len();
                heads
                    .iter()
                    .enumerate()
                    .map(|(r, head)| {
                        head.map_or_else(Vec::new, |h| {
                            native.chunk_of(h, &tokens[r * len..][..len])
                        })
                    })
                    .collect()
            }
            #[cfg(feature = "libtorch")]
            (Tokens::Libtorch(tokens), Net::Libtorch(model)) => {
                super::libtorch_passes::heads(model, tokens, heads)
            }
            #[cfg(feature = "libtorch")]
            _ => unreachable!("a pass's tokens come from the model's own engine"),
        }
    }
}

impl Steering<'_> {
    /// What the policy makes of `sight`: both images cleaned, the proprio normalised, the
    /// goal as `goal`'s tokens (or all `<pad>` beside a goal image, as in training).
    pub(crate) fn prepare(&self, sight: Sight, goal: Vec<i64>, goal_image: Option<Image>) -> Look {
        let Sight {
            step,
            tool,
            mut pick,
            mut pack,
        } = sight;
        crate::perception::clean(&mut pick);
        crate::perception::clean(&mut pack);
        Look {
            step,
            tool: tool.pose,
            pick,
            pack,
            proprio: self.normalization.proprio(&proprio_of(&tool)).to_vec(),
            goal,
            goal_image,
        }
    }

    /// The goal's tokens as this policy gives it: the corner's instruction, or all
    /// `<pad>` when the goal is given as an image.
    pub(crate) fn goal_tokens(&self, goal: Corner) -> Vec<i64> {
        match self.goal_mode {
            GoalMode::Language => tokenize(&instruction(goal), self.goal_tokens),
            GoalMode::Image => vec![0; self.goal_tokens],
        }
    }

    /// What `episode` shows this policy now.
    pub(crate) fn look(&self, episode: &ModelEpisode) -> Look {
        let goal = self.goal_tokens(episode.goal());
        self.prepare(episode.sight(), goal, episode.goal_image().cloned())
    }

    /// ProGSS's choice from row `row` of ρ (MuST; a single-head model runs its one head).
    /// A ρ that is not finite (a model that diverged) fails the episode, named.
    fn choose(
        &self,
        step: u64,
        progress: &Option<(Vec<f32>, usize)>,
        row: usize,
        sequence: &[&Plugin],
        selector: &mut Selector,
    ) -> Result<Choice, String> {
        let (head, chosen, segment, rho) = match (self.kind, progress) {
            (PolicyKind::Must, Some((p, n))) => {
                let all = &p[row * n..(row + 1) * n];
                let rho: Vec<f32> = self.progress_columns.iter().map(|&c| all[c]).collect();
                if let Some(bad) = rho.iter().find(|r| !r.is_finite()) {
                    return Err(format!(
                        "the model's progress estimate is {bad} at step {step}"
                    ));
                }
                let k = selector.select(&rho);
                let segment = k.and_then(|k| {
                    let j = selector.segment(k, rho[k])?;
                    Some(sequence[k].descriptor.segments.get(j)?.to_string())
                });
                // All done: keep running the last skill's head (of the ordering followed,
                // for a task of several sequences), which backs away.
                let last = selector
                    .ordering()
                    .and_then(|o| o.last().copied())
                    .unwrap_or(self.heads.len() - 1);
                let k_run = k.unwrap_or(last);
                (
                    self.heads[k_run],
                    k.map(|k| sequence[k].name().to_string()),
                    segment,
                    rho,
                )
            }
            _ => (0, None, None, Vec::new()),
        };
        Ok(Choice {
            head,
            chosen,
            segment,
            rho,
        })
    }

    /// `look`'s inference from `rows`, the normalised chunk of the head `choice` named. A
    /// chunk that is not finite (a model that diverged) fails the episode, named.
    fn take(&self, look: Look, choice: Choice, rows: &[f32]) -> Result<Inferred, String> {
        let Choice {
            head,
            chosen,
            segment,
            rho,
        } = choice;
        if let Some(bad) = rows.iter().find(|r| !r.is_finite()) {
            return Err(format!(
                "the model's action chunk holds {bad} at step {}",
                look.step
            ));
        }
        let a = self.action_dim;
        let actions: Vec<Action> = rows
            .chunks(a)
            .map(|r| decode(r, self.normalization, &look.tool))
            .collect();
        let inference = Inference {
            step: look.step,
            chosen,
            segment,
            progress: rho,
            tool: look.tool.pos,
            target: actions[0].target.pos,
            suction: actions[0].suction,
        };
        Ok(Inferred {
            head,
            actions,
            inference,
            pick: look.pick,
            pack: look.pack,
        })
    }
}

/// The model policy, shared by the model phase's threads (and by `must serve`'s
/// connections). Only a [`ModelPolicy`] can be wrapped: `Sync` is promised for what its
/// threads do with it, not for any type.
pub(crate) struct Shared<'a, 'p>(&'a ModelPolicy<'p>);

// SAFETY: the threads only start episodes through it (which read the policy's settings,
// not its model), bind the model to another sequence (`must serve`: which reads its
// configuration and head names, no tensor) and run forward passes under `no_grad`, which
// read the model's weights and write none: libtorch tensors (their data and their atomic reference
// counts) may be read from several threads at once, as serving one module from several
// threads does (tch's `CModule` is `Sync` for that reason). `Tensor` is not `Sync` only
// because in general it may be written. The plain-Rust model is plain data, read only
// (its scratch buffers are a pool behind a mutex). Nothing reachable from a `ModelPolicy`
// has interior mutability besides those tensors and that mutex.
unsafe impl Sync for Shared<'_, '_> {}

impl<'a, 'p> Shared<'a, 'p> {
    pub(crate) fn new(policy: &'a ModelPolicy<'p>) -> Self {
        Shared(policy)
    }

    /// The reference (a method, so that a closure captures the wrapper and not its field).
    pub(crate) fn get(&self) -> &'a ModelPolicy<'p> {
        self.0
    }
}
