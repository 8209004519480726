//! World-change redos, the case ProGSS exists for (paper §IV-C): after an expert completes
//! the task, the object is knocked a few centimetres off the goal and a little out of square,
//! and the last skill is demonstrated again from there. Without them, demonstrations never
//! show that skill starting from a near miss, which is exactly where a learned policy is when
//! its own slide stops short, and never show its progress falling when the world undoes it.
//! The redo is its own recording: earlier skills are done throughout it (progress 1), the
//! last one starts again from its pre-skill transit.

use skill_api::geom::{self, Quat};
use skill_api::prelude::SplitMix;
use skill_api::{Action, Pose};

use super::perturb::Perturber;
use super::record::{Outcome, Recording};
use super::runner::{EpisodeSpec, SkillRun, hold};
use super::score::Scorer;
use crate::cell::{self, Cell};
use crate::plugins::{Plugin, SkillHandle};

/// Steps the tool wanders (unrecorded) before the object is moved, so that redos start
/// from the many places a policy's last chunk may have left the tool.
const WANDER_STEPS: usize = 30;
/// Steps the moved object is left to settle before the redo starts.
const SETTLE_STEPS: usize = 10;
/// Offset off the goal along one wall's normal (metres): from just outside the success
/// tolerance to a clear miss.
const MAIN_OFFSET: (f32, f32) = (0.015, 0.045);
/// Offset along the other wall's normal (metres).
const SIDE_OFFSET: f32 = 0.03;
/// Largest yaw knock (radians, about 7°).
const YAW_KNOCK: f32 = 0.12;

/// `pose` moved out of the goal corner `goal`: by a draw from `main` along one wall's
/// normal (which one drawn too), up to `side` along the other's, turned by up to `yaw`
/// either way, and lifted 2 mm so it does not start inside the floor. A redo's knock and
/// `eval --disturb nudge` alike.
pub(super) fn off_corner(
    pose: &Pose,
    goal: skill_api::Corner,
    rng: &mut SplitMix,
    main: (f32, f32),
    side: f32,
    yaw: f32,
) -> Pose {
    let (sx, sy) = goal.signs();
    let main = rng.range(main.0, main.1);
    let side = rng.range(0.0, side);
    let (dx, dy) = if rng.index(2) == 0 {
        (main, side)
    } else {
        (side, main)
    };
    let p = pose;
    Pose {
        pos: [p.pos[0] - sx * dx, p.pos[1] - sy * dy, p.pos[2] + 0.002],
        rot: (Quat::from_yaw(rng.range(-yaw, yaw)) * Quat(p.rot))
            .normalized()
            .0,
    }
}

/// With chance `spec.redo`, knock the object off the goal the completed episode left it at
/// and record the last skill's expert (the last of `skills`) doing it again. `None`
/// when not drawn, when the knock left the object at the goal anyway, or when the redo
/// failed (it is then simply not kept).
pub(super) fn world_change(
    cell: &mut Cell,
    skills: &mut [SkillHandle],
    sequence: &[&Plugin],
    spec: &EpisodeSpec,
) -> Option<Recording> {
    let k = skills.len() - 1;
    let mut rng = SplitMix::new(spec.seed ^ 0x2ED0_5EED_C4A1_9E07);
    if rng.next_f32() >= spec.redo {
        return None;
    }
    let view = cell.view();
    let top = geom::top_point(&view.object);
    let tool = view.tool.pose;
    let wander = Action {
        target: Pose {
            pos: [
                top[0] + rng.range(-0.06, 0.06),
                top[1] + rng.range(-0.06, 0.06),
                rng.range(top[2] + 0.03, tool.pos[2].max(top[2] + 0.04)),
            ],
            rot: tool.rot,
        },
        suction: -1,
    };
    for _ in 0..WANDER_STEPS {
        cell.step(&wander);
    }

    let knocked = off_corner(
        &cell.view().object.pose,
        spec.goal,
        &mut rng,
        MAIN_OFFSET,
        SIDE_OFFSET,
        YAW_KNOCK,
    );
    cell.teleport_object(&knocked);
    let still = Action {
        target: cell.view().tool.pose,
        suction: -1,
    };
    for _ in 0..SETTLE_STEPS {
        cell.step(&still);
    }
    if cell.fault().is_some() || skills[k].success(&cell.view()).unwrap_or(true) {
        return None;
    }

    let mut rec = Recording {
        goal_image: Some(cell::goal_image(cell, spec.goal)),
        ..Recording::default()
    };
    let mut out = Outcome::start(spec.seed, &spec.object.name, spec.goal, sequence);
    let mut perturber = Perturber::new(spec.perturbation, spec.seed ^ 0x2ED0);
    let mut run = SkillRun {
        k,
        stage: k,
        limit: sequence[k].descriptor.step_limit as u64,
        spec,
        perturber: &mut perturber,
        rec: Some(&mut rec),
        disturber: None,
    };
    // Scored from the last skill on: the earlier ones are not redone.
    let mut scorer = Scorer::from_stage(k, cell.steps());
    run.until_done(cell, skills, &mut scorer, &mut out).ok()?;
    hold(cell, skills, &mut scorer, spec, &mut out, None).ok()?;
    Some(rec)
}
