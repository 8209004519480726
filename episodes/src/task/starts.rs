//! Start regions of a task demonstrated in several sequences (paper §V-C, Alg. 1): each
//! region says where the object starts and which orderings of the task's skills were
//! demonstrated from there. The paper's multi-sequence pick-n-pack: from the picking tote's
//! centre the object may be flipped before or after it is picked and packed; from the edge
//! it must be flipped first.

use serde::Deserialize;
use skill_api::geom::{self, Quat};
use skill_api::prelude::SplitMix;
use skill_api::{CellGeometry, Corner, ObjectShape, ObjectSpec, Pose, SceneSpec};

/// Height of the tool above the floor at a standing start (flip's own start height).
const START_TOOL_HEIGHT: f32 = 0.32;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct StartFile {
    /// The region's name, as the report's `sequences` gives it (e.g. `centre`, `edge`).
    region: String,
    /// The orderings of the task's skills demonstrated from this region.
    sequences: Vec<Vec<String>>,
    /// The object stands on its end, its centre drawn uniformly from these ranges
    /// (`[[x0, x1], [y0, y1]]`, metres from the picking tote's centre).
    #[serde(default)]
    standing: Option<[[f32; 2]; 2]>,
    /// The scene is the one this skill's own sampler draws.
    #[serde(default)]
    sampler: Option<String>,
}

/// Where an episode of a start region begins.
#[derive(Clone, Debug, PartialEq)]
pub enum Placement {
    /// The object stands on its end, its centre drawn from `[[x0, x1], [y0, y1]]` (metres
    /// from the picking tote's centre), the tool above the tote's centre.
    Standing { range: [[f32; 2]; 2] },
    /// The scene of this skill's own sampler (a position into the task's skills).
    Sampler(usize),
}

/// A checked start region.
#[derive(Clone, Debug, PartialEq)]
pub struct Start {
    pub region: String,
    pub place: Placement,
    /// Orderings demonstrated from here, as positions into the task's skills.
    pub sequences: Vec<Vec<usize>>,
}

/// A sequence's own checks: not empty, no skill twice.
pub(super) fn check_sequence(sequence: &[String], what: &str) -> Result<(), String> {
    if sequence.is_empty() {
        return Err(format!("{what} is empty"));
    }
    for (i, s) in sequence.iter().enumerate() {
        if sequence[..i].contains(s) {
            return Err(format!("skill `{s}` appears twice in {what}"));
        }
    }
    Ok(())
}

/// Check the start regions: the task's skills (in the order they first appear) and the
/// regions with their orderings as positions into them.
pub(super) fn check(files: &[StartFile]) -> Result<(Vec<String>, Vec<Start>), String> {
    let mut skills: Vec<String> = Vec::new();
    for (i, f) in files.iter().enumerate() {
        if f.region.is_empty() {
            return Err(format!("start {} has an empty `region`", i + 1));
        }
        if files[..i].iter().any(|o| o.region == f.region) {
            return Err(format!("region `{}` is listed twice in `starts`", f.region));
        }
        if f.sequences.is_empty() {
            return Err(format!("region `{}` lists no `sequences`", f.region));
        }
        for s in &f.sequences {
            check_sequence(s, &format!("a sequence of region `{}`", f.region))?;
            for name in s {
                if !skills.contains(name) {
                    skills.push(name.clone());
                }
            }
        }
    }
    // Every ordering runs every skill of the task: the report's columns and the task's
    // completion count them all.
    for f in files {
        for s in &f.sequences {
            if s.len() != skills.len() {
                return Err(format!(
                    "sequence [{}] of region `{}` does not run every skill of the task ({})",
                    s.join(", "),
                    f.region,
                    skills.join(", ")
                ));
            }
        }
    }
    let tote = crate::cell::geometry().pick_tote;
    let starts = files
        .iter()
        .map(|f| {
            let place = match (&f.standing, &f.sampler) {
                (Some(range), None) => {
                    for (axis, r) in range.iter().enumerate() {
                        let half = tote.inner_half[axis];
                        if !(r[0] < r[1] && -half < r[0] && r[1] < half) {
                            return Err(format!(
                                "region `{}`: `standing` range [{}, {}] must be increasing and inside the picking tote's floor (±{half} m)",
                                f.region, r[0], r[1]
                            ));
                        }
                    }
                    Placement::Standing { range: *range }
                }
                (None, Some(name)) => Placement::Sampler(
                    skills.iter().position(|s| s == name).ok_or_else(|| {
                        format!(
                            "region `{}`: `sampler` names `{name}`, which is not a skill of the task",
                            f.region
                        )
                    })?,
                ),
                _ => {
                    return Err(format!(
                        "region `{}` needs exactly one of `standing` (a range) and `sampler` (a skill)",
                        f.region
                    ));
                }
            };
            let sequences = f
                .sequences
                .iter()
                .map(|s| {
                    s.iter()
                        .map(|n| skills.iter().position(|k| k == n).expect("listed above"))
                        .collect::<Vec<_>>()
                })
                .collect::<Vec<_>>();
            for (j, s) in sequences.iter().enumerate() {
                if sequences[..j].contains(s) {
                    return Err(format!(
                        "region `{}` lists sequence [{}] twice",
                        f.region,
                        f.sequences[j].join(", ")
                    ));
                }
            }
            Ok(Start {
                region: f.region.clone(),
                place,
                sequences,
            })
        })
        .collect::<Result<Vec<_>, String>>()?;
    for (i, a) in starts.iter().enumerate() {
        for b in &starts[..i] {
            if overlap(&a.place, &b.place) {
                return Err(format!(
                    "start regions `{}` and `{}` overlap",
                    b.region, a.region
                ));
            }
        }
    }
    Ok((skills, starts))
}

/// Whether two placements can start the same scene: standing ranges that share an area,
/// or the same skill's sampler. (A sampler's scenes are its plugin's: a standing region is
/// not compared with them.)
fn overlap(a: &Placement, b: &Placement) -> bool {
    match (a, b) {
        (Placement::Standing { range: p }, Placement::Standing { range: q }) => {
            (0..2).all(|i| p[i][0] < q[i][1] && q[i][0] < p[i][1])
        }
        (Placement::Sampler(x), Placement::Sampler(y)) => x == y,
        _ => false,
    }
}

/// An episode's start region and, for an expert, the ordering it demonstrates: both drawn
/// from the episode's seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StartDraw {
    /// Index into the task's `starts`.
    pub start: usize,
    /// Index into that start's `sequences`.
    pub sequence: usize,
}

impl StartDraw {
    /// The draw for the episode of `seed` among `starts` (none for a task of one sequence).
    pub fn of(starts: &[Start], seed: u64) -> Option<StartDraw> {
        if starts.is_empty() {
            return None;
        }
        let mut rng = SplitMix::new(seed ^ 0x0005_E90E_4CE5);
        let start = rng.index(starts.len());
        let sequence = rng.index(starts[start].sequences.len());
        Some(StartDraw { start, sequence })
    }
}

/// The scene of a standing start: the object on its end at a drawn point of `range`
/// (metres from the picking tote's centre), turned by a drawn yaw; the tool above the tote's
/// centre.
pub fn standing_scene(
    seed: u64,
    object: &ObjectSpec,
    cell: &CellGeometry,
    goal: Corner,
    range: [[f32; 2]; 2],
) -> SceneSpec {
    let mut rng = SplitMix::new(seed ^ 0x57A4D);
    let tote = &cell.pick_tote;
    let h = object.half_extents;
    let long = match object.shape {
        ObjectShape::Cylinder => 2,
        ObjectShape::Cuboid => geom::long_axis_index(h),
    };
    let yaw = rng.range(-std::f32::consts::PI, std::f32::consts::PI);
    // The long axis up; the other two (in cyclic order, so the frame is right-handed)
    // level, turned by `yaw`.
    let (a, b) = ((long + 1) % 3, (long + 2) % 3);
    let mut cols = [[0.0f32; 3]; 3];
    cols[long] = [0.0, 0.0, 1.0];
    cols[a] = [yaw.cos(), yaw.sin(), 0.0];
    cols[b] = [-yaw.sin(), yaw.cos(), 0.0];
    let rot = Quat::from_axes(cols[0], cols[1], cols[2]);
    let x = tote.center[0] + rng.range(range[0][0], range[0][1]);
    let y = tote.center[1] + rng.range(range[1][0], range[1][1]);
    SceneSpec {
        object_pose: Pose {
            pos: [x, y, tote.center[2] + h[long] + 0.002],
            rot: rot.0,
        },
        tool_pose: Pose::at([tote.center[0], tote.center[1], START_TOOL_HEIGHT]),
        object_in_cup: false,
        goal,
    }
}
