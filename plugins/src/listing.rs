//! What `must skills` lists: each discovered plugin's descriptor and where its code runs,
//! with what a model made of its head where one is given, and the files that failed to load.

use serde::Serialize;

use crate::Registry;

/// One discovered plugin.
#[derive(Serialize)]
pub struct Entry {
    pub name: String,
    pub version: String,
    pub api_version: String,
    pub file: String,
    pub segments: Vec<String>,
    pub threshold: f32,
    pub summary: String,
    /// Where its code runs: `in-process`, or `isolated` (a child process per instance).
    pub runs: &'static str,
    /// With a model: whether it has a head for this skill.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trained: Option<bool>,
    /// With a model: how its head was made (trained, expanded, finetuned), or `untrained`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub head: Option<String>,
}

/// A file in a plugin folder that is not a loadable plugin, and why.
#[derive(Serialize)]
pub struct ErrorEntry {
    pub file: String,
    pub error: String,
}

#[derive(Serialize)]
pub struct Listing {
    pub skills: Vec<Entry>,
    pub errors: Vec<ErrorEntry>,
}

impl Listing {
    /// `registry`'s plugins and failed files; `head(skill)` says, given a model, whether it
    /// has the skill's head and how it was made.
    pub fn of(registry: &Registry, head: impl Fn(&str) -> Option<(bool, String)>) -> Listing {
        let skills = registry
            .plugins
            .iter()
            .map(|p| {
                let (trained, head) = head(p.name()).unzip();
                Entry {
                    name: p.name().to_string(),
                    version: p.version().to_string(),
                    api_version: p.api_version.to_string(),
                    file: p.path.display().to_string(),
                    segments: p.segments(),
                    threshold: p.descriptor.threshold,
                    summary: p.descriptor.summary.to_string(),
                    runs: if p.isolated() {
                        "isolated"
                    } else {
                        "in-process"
                    },
                    trained,
                    head,
                }
            })
            .collect();
        let errors = registry
            .errors
            .iter()
            .map(|e| ErrorEntry {
                file: e.path.display().to_string(),
                error: e.reason.clone(),
            })
            .collect();
        Listing { skills, errors }
    }

    /// The skills as a table, a line each (with a `head` column given a model).
    pub fn table(&self) -> String {
        let with_model = self.skills.iter().any(|s| s.head.is_some());
        let mut out = format!(
            "{:<8} {:<8} {:<5} {:<24} {:<6} {:<10} {}file\n",
            "skill",
            "version",
            "api",
            "segments",
            "θ",
            "runs",
            if with_model { "head       " } else { "" }
        );
        for s in &self.skills {
            out += &format!(
                "{:<8} {:<8} {:<5} {:<24} {:<6} {:<10} {}{}\n",
                s.name,
                s.version,
                s.api_version,
                s.segments.join(","),
                s.threshold,
                s.runs,
                s.head
                    .as_ref()
                    .map(|h| format!("{h:<11}"))
                    .unwrap_or_default(),
                s.file
            );
        }
        out
    }
}
