//! Hand-overs: the state of the cell when a skill took over in a task episode (ProGSS first
//! chose it, or the expert chain reached it). A skill's own scene sampler starts it from
//! tidy states; the states a task really hands it are what `regress --starts` replays, so
//! that a skill that fails inside tasks fails its suite too.

use serde::{Deserialize, Serialize};
use skill_api::{CellView, Corner, Pose, SceneSpec};

/// One skill's start in a recorded episode.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Handover {
    pub skill: String,
    /// The episode's control step when the skill took over.
    pub step: u64,
    pub object: String,
    pub goal: String,
    /// Position and quaternion (x, y, z, w).
    pub object_pose: [f32; 7],
    pub tool_pose: [f32; 7],
    /// The cup held the object.
    pub held: bool,
}

fn flat(p: &Pose) -> [f32; 7] {
    [
        p.pos[0], p.pos[1], p.pos[2], p.rot[0], p.rot[1], p.rot[2], p.rot[3],
    ]
}

fn pose(v: &[f32; 7]) -> Pose {
    Pose {
        pos: [v[0], v[1], v[2]],
        rot: [v[3], v[4], v[5], v[6]],
    }
}

impl Handover {
    /// `skill` taking over from the cell as `view` shows it.
    pub fn of(skill: &str, view: &CellView, object: &str) -> Handover {
        Handover {
            skill: skill.to_string(),
            step: view.step,
            object: object.to_string(),
            goal: view.goal.name().to_string(),
            object_pose: flat(&view.object.pose),
            tool_pose: flat(&view.tool.pose),
            held: view.tool.attached,
        }
    }

    /// The start it gives the skill alone (the object at rest where it was), or why it
    /// cannot: a goal or a pose that is not one.
    pub fn scene(&self) -> Result<SceneSpec, String> {
        let goal =
            Corner::from_name(&self.goal).ok_or_else(|| format!("unknown goal `{}`", self.goal))?;
        let finite = self
            .object_pose
            .iter()
            .chain(&self.tool_pose)
            .all(|v| v.is_finite());
        let unit = |q: &[f32]| (q.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-3;
        if !finite || !unit(&self.object_pose[3..]) || !unit(&self.tool_pose[3..]) {
            return Err(
                "a pose that is not finite or whose rotation is not a unit quaternion".into(),
            );
        }
        Ok(SceneSpec {
            object_pose: pose(&self.object_pose),
            tool_pose: pose(&self.tool_pose),
            object_in_cup: self.held,
            goal,
        })
    }
}

/// Read hand-overs from `path`: an `eval` output folder or its `handovers.jsonl`, one
/// hand-over a line. Every error names the file and line.
pub fn read(path: &std::path::Path) -> anyhow::Result<Vec<Handover>> {
    let file = if path.is_dir() {
        path.join(HANDOVERS_FILE)
    } else {
        path.to_path_buf()
    };
    let text = std::fs::read_to_string(&file)
        .map_err(|e| anyhow::anyhow!("--starts {}: {e}", file.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let h: Handover = serde_json::from_str(l).map_err(|e| {
                anyhow::anyhow!(
                    "--starts {}: line {}: not a hand-over: {e}",
                    file.display(),
                    i + 1
                )
            })?;
            h.scene()
                .map_err(|e| anyhow::anyhow!("--starts {}: line {}: {e}", file.display(), i + 1))?;
            Ok(h)
        })
        .collect()
}

/// The file `eval` writes its episodes' hand-overs to, beside `report.json`.
pub const HANDOVERS_FILE: &str = "handovers.jsonl";
