//! Task files: the skill sequence (or several, by start region), goals, objects and limits
//! of a task (TOML).

mod starts;

use std::path::{Path, PathBuf};

use serde::Deserialize;
use skill_api::Corner;

use crate::cell::{Catalogue, ObjectKind};

pub use self::starts::{Placement, Start, StartDraw, standing_scene};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TaskFile {
    name: String,
    /// One sequence; a task of several lists `starts` instead.
    #[serde(default)]
    sequence: Vec<String>,
    #[serde(default)]
    starts: Vec<starts::StartFile>,
    /// Skills whose tests must all hold through the hold window (default: the last one
    /// of the sequence that ran).
    #[serde(default)]
    finish: Vec<String>,
    goals: Vec<String>,
    objects: Vec<String>,
    step_limit: u64,
    hold_steps: u64,
}

/// A checked task.
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    pub name: String,
    pub path: PathBuf,
    /// The task's skills: for one sequence in execution order; for several (`starts`), in
    /// the order they first appear in them. Everything indexed by skill (heads, report
    /// columns, a dataset's skill list) follows this order.
    pub sequence: Vec<String>,
    /// Start regions, each with the sequences demonstrated from it (paper Alg. 1); empty
    /// for a task of one sequence, which starts from its first skill's sampler.
    pub starts: Vec<Start>,
    /// Positions (into `sequence`) of the skills whose tests must all hold through the
    /// hold window; empty: the last skill of the sequence that ran.
    pub finish: Vec<usize>,
    pub goals: Vec<Corner>,
    /// Default objects (names from the catalogue).
    pub objects: Vec<String>,
    pub step_limit: u64,
    pub hold_steps: u64,
}

impl Task {
    /// Read and check a task file; every error names the file.
    pub fn load(path: &Path, catalogue: &Catalogue) -> anyhow::Result<Task> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("task file {}: {e}", path.display()))?;
        Task::parse(&text, path, catalogue)
    }

    pub fn parse(text: &str, path: &Path, catalogue: &Catalogue) -> anyhow::Result<Task> {
        let bad = |msg: String| anyhow::anyhow!("task file {}: {msg}", path.display());
        let file: TaskFile =
            toml::from_str(text).map_err(|e| bad(e.message().replace('\n', " ")))?;
        let (sequence, starts) = match (file.sequence.is_empty(), file.starts.is_empty()) {
            (false, false) => {
                return Err(bad(
                    "give either `sequence` (one) or `starts` (several sequences by start region), not both".into(),
                ));
            }
            (true, true) => return Err(bad("`sequence` is empty".into())),
            (false, true) => {
                starts::check_sequence(&file.sequence, "`sequence`").map_err(bad)?;
                (file.sequence, Vec::new())
            }
            (true, false) => starts::check(&file.starts).map_err(bad)?,
        };
        let finish = file
            .finish
            .iter()
            .map(|f| {
                sequence.iter().position(|s| s == f).ok_or_else(|| {
                    bad(format!(
                        "`finish` names `{f}`, which is not a skill of the task"
                    ))
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let goals = file
            .goals
            .iter()
            .map(|g| {
                Corner::from_name(g).ok_or_else(|| {
                    bad(format!(
                        "unknown goal `{g}` (expected top-left, top-right, bottom-left or bottom-right)"
                    ))
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        if goals.is_empty() {
            return Err(bad("`goals` is empty".into()));
        }
        for o in &file.objects {
            catalogue.get(o).map_err(|e| bad(e.to_string()))?;
        }
        if file.step_limit == 0 {
            return Err(bad("`step_limit` must be positive".into()));
        }
        Ok(Task {
            name: file.name,
            path: path.to_path_buf(),
            sequence,
            starts,
            finish,
            goals,
            objects: file.objects,
            step_limit: file.step_limit,
            hold_steps: file.hold_steps,
        })
    }
}

/// Steps a skill run alone keeps its success before it counts (its own episodes end there).
pub const SOLO_HOLD_STEPS: u64 = 1;

impl Task {
    /// A skill alone, from its own scene sampler: the task of its regression suite and of a
    /// fine-tuning run given no task. Every goal, the long box, the skill's own step limit.
    pub fn solo(plugin: &crate::plugins::Plugin) -> Task {
        let limit = plugin.descriptor.step_limit as u64;
        Task {
            name: format!("{}-alone", plugin.name()),
            path: plugin.path.clone(),
            sequence: vec![plugin.name().to_string()],
            starts: Vec::new(),
            finish: Vec::new(),
            goals: Corner::ALL.to_vec(),
            objects: vec!["long-box".to_string()],
            step_limit: limit + SOLO_HOLD_STEPS,
            hold_steps: SOLO_HOLD_STEPS,
        }
    }
}

/// How a model is told the goal (paper §V-A: language- or image-conditioned).
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum GoalMode {
    /// The instruction, e.g. "pack the object into the top left corner".
    #[default]
    Language,
    /// The goal image: the empty packing tote with the goal corner's quarter marked.
    Image,
}

impl GoalMode {
    pub fn is_language(&self) -> bool {
        *self == GoalMode::Language
    }

    pub fn name(self) -> &'static str {
        match self {
            GoalMode::Language => "language",
            GoalMode::Image => "image",
        }
    }
}

/// The instruction for a goal corner, as a user would say it.
pub fn instruction(goal: skill_api::Corner) -> String {
    format!(
        "pack the object into the {} corner",
        goal.name().replace('-', " ")
    )
}

/// Objects named on the command line, or the task's own.
pub fn resolve_objects(
    names: &[String],
    task: &Task,
    catalogue: &Catalogue,
) -> anyhow::Result<Vec<ObjectKind>> {
    let names = if names.is_empty() {
        &task.objects
    } else {
        names
    };
    if names.is_empty() {
        anyhow::bail!(
            "no objects: give --objects or list `objects` in {}",
            task.path.display()
        );
    }
    names
        .iter()
        .map(|n| {
            catalogue
                .get(n)
                .cloned()
                .map_err(|e| anyhow::anyhow!("--objects: {e}"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> anyhow::Result<Task> {
        Task::parse(text, Path::new("t.toml"), &Catalogue::builtin())
    }

    const GOOD: &str = "name='x'\nsequence=['pick']\ngoals=['top-left']\nobjects=['long-box']\nstep_limit=10\nhold_steps=5\n";

    #[test]
    fn shipped_task_parses() {
        let t = Task::load(
            Path::new(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../tasks/pick-n-pack.toml"
            )),
            &Catalogue::builtin(),
        )
        .unwrap();
        assert_eq!(t.sequence, ["flip", "pick", "pack", "push"]);
        assert_eq!(t.goals.len(), 4);
    }

    #[test]
    fn good_task_parses() {
        assert_eq!(parse(GOOD).unwrap().hold_steps, 5);
    }

    #[test]
    fn unknown_field_is_named_with_file() {
        let e = parse(&format!("{GOOD}colour='red'\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("t.toml") && e.contains("colour"), "{e}");
    }

    #[test]
    fn unknown_goal_and_object_are_refused() {
        let e = parse(&GOOD.replace("top-left", "middle"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("middle"), "{e}");
        let e = parse(&GOOD.replace("long-box", "teapot"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("teapot"), "{e}");
    }

    #[test]
    fn the_multi_sequence_task_parses_into_regions_and_orderings() {
        let t = Task::load(
            Path::new(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../tasks/multi-sequence.toml"
            )),
            &Catalogue::builtin(),
        )
        .unwrap();
        assert_eq!(t.sequence, ["flip", "pick", "pack"]);
        assert_eq!(t.finish, [0, 2]);
        assert_eq!(t.starts.len(), 2);
        assert_eq!(t.starts[0].region, "centre");
        assert_eq!(t.starts[0].sequences, [vec![0, 1, 2], vec![1, 2, 0]]);
        assert_eq!(t.starts[1].place, Placement::Sampler(0));
        // The draw is fixed by the seed and reaches every region and ordering.
        let draws: std::collections::HashSet<(usize, usize)> = (0..200)
            .filter_map(|seed| StartDraw::of(&t.starts, seed))
            .map(|d| (d.start, d.sequence))
            .collect();
        assert_eq!(draws.len(), 3, "{draws:?}");
        assert_eq!(StartDraw::of(&t.starts, 7), StartDraw::of(&t.starts, 7));
    }

    const STARTS: &str = "name='m'\ngoals=['top-left']\nobjects=['long-box']\nstep_limit=10\nhold_steps=5\n\
        [[starts]]\nregion='a'\nstanding=[[-0.05,0.05],[-0.05,0.05]]\nsequences=[['flip','pick'],['pick','flip']]\n\
        [[starts]]\nregion='b'\nsampler='flip'\nsequences=[['flip','pick']]\n";

    #[test]
    fn bad_starts_are_refused_naming_the_file_and_value() {
        assert!(parse(STARTS).is_ok());
        let cases = [
            (STARTS.replace("region='b'", "region='a'"), "listed twice"),
            (
                STARTS.replace("sampler='flip'", "standing=[[0.0,0.1],[0.0,0.1]]"),
                "overlap",
            ),
            (STARTS.replace("sampler='flip'", "sampler='push'"), "`push`"),
            (
                STARTS.replace("sequences=[['flip','pick']]\n", "sequences=[['flip']]\n"),
                "every skill",
            ),
            (
                STARTS.replace("[-0.05,0.05],[-0.05", "[-0.05,0.3],[-0.05"),
                "inside",
            ),
            (format!("{STARTS}finish=['pack']\n"), "`finish`"),
            (format!("sequence=['pick']\n{STARTS}"), "not both"),
            (
                STARTS.replace(
                    "sampler='flip'\n",
                    "sampler='flip'\nstanding=[[0.1,0.2],[0.1,0.2]]\n",
                ),
                "exactly one",
            ),
        ];
        for (text, want) in cases {
            let e = parse(&text).unwrap_err().to_string();
            assert!(
                e.starts_with("task file t.toml:") && e.contains(want),
                "{want}: {e}"
            );
        }
    }

    #[test]
    fn malformed_toml_is_refused() {
        let e = parse("name = [").unwrap_err().to_string();
        assert!(e.starts_with("task file t.toml:"), "{e}");
    }
}
