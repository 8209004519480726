//! Task files: the skill sequence, goals, objects and limits of a task (TOML).

use std::path::{Path, PathBuf};

use serde::Deserialize;
use skill_api::Corner;

use crate::cell::{Catalogue, ObjectKind};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TaskFile {
    name: String,
    sequence: Vec<String>,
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
    /// Skill names in execution order.
    pub sequence: Vec<String>,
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
        if file.sequence.is_empty() {
            return Err(bad("`sequence` is empty".into()));
        }
        for (i, s) in file.sequence.iter().enumerate() {
            if file.sequence[..i].contains(s) {
                return Err(bad(format!("skill `{s}` appears twice in `sequence`")));
            }
        }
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
            sequence: file.sequence,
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
    fn malformed_toml_is_refused() {
        let e = parse("name = [").unwrap_err().to_string();
        assert!(e.starts_with("task file t.toml:"), "{e}");
    }
}
