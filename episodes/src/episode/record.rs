//! What an episode leaves behind: the outcome, and optionally every step for a dataset.

use skill_api::geom::{self, Quat};
use skill_api::{Action, CellView, Corner, Pose};

use crate::cell::Image;

/// Proprio features: tool position (3), tool rotation vector (3), suction on, attached.
pub const PROPRIO_DIM: usize = 8;
/// Action features: target position (3), target rotation vector (3), suction command.
pub const ACTION_DIM: usize = 7;

pub fn proprio(view: &CellView) -> [f32; PROPRIO_DIM] {
    proprio_of(&view.tool)
}

/// [`proprio`] of the tool alone (what a robot's arm reports).
pub fn proprio_of(t: &skill_api::ToolView) -> [f32; PROPRIO_DIM] {
    let r = skill_api::geom::Quat(t.pose.rot).to_rotvec();
    [
        t.pose.pos[0],
        t.pose.pos[1],
        t.pose.pos[2],
        r[0],
        r[1],
        r[2],
        t.suction_on as u8 as f32,
        t.attached as u8 as f32,
    ]
}

/// An action as a policy predicts it: relative to the tool pose it was observed at (the
/// first six proprio features). Position is the world-aligned offset from the tool,
/// rotation the rotation vector of `target · tool⁻¹`; suction is unchanged. A chunk in this
/// frame reads the same wherever the tool is, so a head learns motions, not coordinates.
pub fn to_tool_frame(
    action: &[f32; ACTION_DIM],
    proprio: &[f32; PROPRIO_DIM],
) -> [f32; ACTION_DIM] {
    let tool = Quat::from_rotvec([proprio[3], proprio[4], proprio[5]]);
    let target = Quat::from_rotvec([action[3], action[4], action[5]]);
    let r = (target * tool.conj()).normalized().to_rotvec();
    [
        action[0] - proprio[0],
        action[1] - proprio[1],
        action[2] - proprio[2],
        r[0],
        r[1],
        r[2],
        action[6],
    ]
}

/// The inverse of [`to_tool_frame`]: the world action of a relative one, for a tool at
/// `tool`. Suction above zero switches on, otherwise off.
pub fn from_tool_frame(rel: &[f32], tool: &Pose) -> Action {
    let rot = (Quat::from_rotvec([rel[3], rel[4], rel[5]]) * Quat(tool.rot)).normalized();
    Action {
        target: Pose {
            pos: [
                tool.pos[0] + rel[0],
                tool.pos[1] + rel[1],
                tool.pos[2] + rel[2],
            ],
            rot: rot.0,
        },
        suction: if rel[6] > 0.0 { 1 } else { -1 },
    }
}

pub fn action_vector(a: &Action) -> [f32; ACTION_DIM] {
    let r = skill_api::geom::Quat(a.target.rot).normalized().to_rotvec();
    [
        a.target.pos[0],
        a.target.pos[1],
        a.target.pos[2],
        r[0],
        r[1],
        r[2],
        a.suction as f32,
    ]
}

/// One control step as recorded for a dataset. `proprio` is what was observed before
/// `action` was applied; `contact` is whether the tool touched the object during the step.
#[derive(Clone, Debug, PartialEq)]
pub struct StepRecord {
    pub proprio: [f32; PROPRIO_DIM],
    pub action: [f32; ACTION_DIM],
    /// Index into the task's sequence of the skill acting.
    pub skill: u16,
    pub segment: u16,
    pub contact: bool,
    /// The step ran a perturbed action rather than the expert's (see `Perturbation`).
    pub perturbed: bool,
    /// Privileged object pose (position, quaternion), for debugging and state baselines.
    pub object_pose: [f32; 7],
}

/// The full recording of one episode.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    pub steps: Vec<StepRecord>,
    /// Camera images every `obs_stride` steps, taken before that step's action.
    pub pick_images: Vec<Image>,
    pub pack_images: Vec<Image>,
    pub goal_image: Option<Image>,
    /// A world-change redo of the last skill that followed this episode, if one was drawn
    /// and the expert completed it (see `EpisodeSpec::redo`).
    pub redo: Option<Box<Recording>>,
    /// The order the skills ran in (positions into the task's skills), for a task of
    /// several sequences; `None`: as the task lists them.
    pub ordering: Option<Vec<u16>>,
}

impl Recording {
    /// Start the recording again from the cell as it is (a disturbance undid the task:
    /// what led there is not a demonstration of the task, what follows is).
    pub fn restart(&mut self) {
        self.steps.clear();
        self.pick_images.clear();
        self.pack_images.clear();
    }
}

/// How one skill of the sequence went.
#[derive(Clone, Debug, PartialEq)]
pub struct SkillOutcome {
    pub name: String,
    /// The skill is done: its success test held, or (under a model) a later skill's test
    /// held first, so the task went on past it.
    pub completed: bool,
    /// Its own success test held (the strict count: a learned policy may hand a skill on
    /// before its own end state, e.g. pick grasping before center's cup has risen clear).
    pub own_test: bool,
    /// Steps the skill was active.
    pub steps: u64,
    /// Per segment: whether its test held while the skill was active.
    pub segments: Vec<bool>,
}

/// Where the object ended, measured against the goal corner: what tells a near miss (a
/// slide that stopped a centimetre short) from a lost object in a failed episode's report.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FinalObject {
    /// Centre, metres.
    pub position: [f32; 3],
    /// Gaps between the object's footprint and the goal corner's two walls (x wall, y wall),
    /// centimetres; negative where it overlaps one.
    pub corner_gaps_cm: [f32; 2],
    /// Yaw of the object's long axis away from square to the walls, degrees.
    pub off_square_deg: f32,
    /// Tilt of the face nearest up away from level, degrees (a box wedged against a wall
    /// is square but tilted).
    pub tilt_deg: f32,
    /// Still held by the suction cup.
    pub held: bool,
}

impl FinalObject {
    pub fn of(view: &CellView) -> FinalObject {
        let [gx, gy] = geom::corner_gaps(view);
        FinalObject {
            position: view.object.pose.pos,
            corner_gaps_cm: [gx * 100.0, gy * 100.0],
            off_square_deg: geom::yaw_to_square(geom::long_axis_yaw(&view.object))
                .to_degrees()
                .abs(),
            tilt_deg: geom::rest(&view.object).tilt.to_degrees(),
            held: view.tool.attached,
        }
    }
}

impl std::fmt::Display for FinalObject {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [gx, gy] = self.corner_gaps_cm;
        write!(
            f,
            "object {gx:.1} and {gy:.1} cm from the goal corner's walls, {:.1}° off square, \
             {:.1}° tilted, {}",
            self.off_square_deg,
            self.tilt_deg,
            if self.held { "held" } else { "released" }
        )
    }
}

/// How an episode went.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub seed: u64,
    pub object: String,
    pub goal: Corner,
    pub skills: Vec<SkillOutcome>,
    /// Every skill completed and the object then stayed at the goal for the hold window.
    pub completed: bool,
    /// Steps until the object had stayed at the goal for the hold window.
    pub execution_steps: Option<u64>,
    pub total_steps: u64,
    /// Why the episode failed, when it did.
    pub failure: Option<String>,
    /// It failed because a call into a plugin failed (a panic, a refusal, a crash or a
    /// time-out), not on the task's own terms.
    pub plugin_fault: bool,
    /// Where the object was when the episode ended (model episodes).
    pub final_object: Option<FinalObject>,
    /// Each skill's first start in the episode, in order.
    pub handovers: Vec<super::Handover>,
    /// What the world did to the episode (`eval --disturb`).
    pub disturbance: Option<super::Disturbed>,
    /// For a task of several sequences: the start region and the ordering that ran.
    pub start: Option<TakenStart>,
    /// Closed loop, MuST: how often the stall watchdog rewound the tool.
    pub rewinds: usize,
}

/// The start region of an episode of a task of several sequences, and the ordering of its
/// skills that ran (the expert's drawn one; under a model, the one whose first skill was
/// acting when the tool first touched the object; empty where no skill was chosen by then).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TakenStart {
    pub region: String,
    pub ordering: Vec<String>,
}

impl TakenStart {
    /// The ordering's name, its skills joined by `>` (e.g. `flip>pick>pack`).
    pub fn ordering_name(&self) -> String {
        self.ordering.join(">")
    }
}

impl Outcome {
    /// Names of the skills for which `pick` holds, in sequence order.
    pub fn skill_names(&self, pick: impl Fn(&SkillOutcome) -> bool) -> Vec<String> {
        self.skills
            .iter()
            .filter(|s| pick(s))
            .map(|s| s.name.clone())
            .collect()
    }

    /// An episode not yet run: nothing completed.
    pub fn start(
        seed: u64,
        object: &str,
        goal: Corner,
        sequence: &[&crate::plugins::Plugin],
    ) -> Outcome {
        Outcome {
            seed,
            object: object.to_string(),
            goal,
            skills: sequence
                .iter()
                .map(|p| SkillOutcome {
                    name: p.name().to_string(),
                    completed: false,
                    own_test: false,
                    steps: 0,
                    segments: vec![false; p.descriptor.segments.len()],
                })
                .collect(),
            handovers: Vec::new(),
            disturbance: None,
            start: None,
            rewinds: 0,
            completed: false,
            execution_steps: None,
            total_steps: 0,
            failure: None,
            plugin_fault: false,
            final_object: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tool_frame_round_trips() {
        let tool = Pose {
            pos: [0.1, -0.2, 0.3],
            rot: Quat::from_rotvec([0.3, -0.5, 1.2]).0,
        };
        let r = Quat(tool.rot).to_rotvec();
        let proprio = [
            tool.pos[0],
            tool.pos[1],
            tool.pos[2],
            r[0],
            r[1],
            r[2],
            1.0,
            0.0,
        ];
        let target = Action {
            target: Pose {
                pos: [0.15, -0.1, 0.2],
                rot: Quat::from_rotvec([-0.2, 0.4, 2.0]).0,
            },
            suction: 1,
        };
        let rel = to_tool_frame(&action_vector(&target), &proprio);
        assert!((rel[0] - 0.05).abs() < 1e-6 && (rel[2] + 0.1).abs() < 1e-6);
        let back = from_tool_frame(&rel, &tool);
        for i in 0..3 {
            assert!((back.target.pos[i] - target.target.pos[i]).abs() < 1e-5);
        }
        assert!(Quat(back.target.rot).angle_to(Quat(target.target.rot)) < 1e-4);
        assert_eq!(back.suction, 1);
        // The tool's own pose is the zero of the frame.
        let here = to_tool_frame(
            &[proprio[0], proprio[1], proprio[2], r[0], r[1], r[2], -1.0],
            &proprio,
        );
        assert!(here[..6].iter().all(|v| v.abs() < 1e-5));
        assert_eq!(from_tool_frame(&here, &tool).suction, -1);
    }
}
