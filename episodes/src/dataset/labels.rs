//! Object-centric progress labels (paper §IV-B).
//!
//! Each skill's part of an episode has three phases: pre-skill transit, execution (from the
//! tool's first to its last contact with the object) and post-skill transit. For skill `i`:
//! `ρ = 0` before its part; `ρ = α = 1 − t/M` in pre-skill transit, where `t` is this
//! episode's execution length and `M` the longest among this skill's demonstrations; `ρ`
//! rises linearly from `α` to 1 during execution, in stages for a skill of several segments
//! (segment `j` rises from `α_{j−1}` to `α_{j−1} + (1 − α)·T_j/ΣT`); `ρ = 1` afterwards. A
//! skill not in the episode's sequence is 1 throughout.

/// What the labeller needs from one recorded episode.
#[derive(Clone, Debug)]
pub struct EpisodeTrace<'a> {
    /// Per step: index (into the dataset's skill list) of the acting skill.
    pub skill: &'a [u16],
    /// Per step: segment the acting skill was in.
    pub segment: &'a [u16],
    /// Per step: whether the tool touched the object.
    pub contact: &'a [bool],
    /// The episode's sequence, as indices into the dataset's skill list.
    pub sequence: &'a [u16],
}

/// The steps `[start, end)` a skill was active, and its execution `[c0, c1]` if it touched.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Part {
    start: usize,
    end: usize,
    execution: Option<(usize, usize)>,
}

fn part(trace: &EpisodeTrace, position: usize) -> Part {
    let t = trace.skill.len();
    let rank = |s: u16| {
        trace
            .sequence
            .iter()
            .position(|&q| q == s)
            .unwrap_or(usize::MAX)
    };
    // Skills run in sequence order, so a skill's part starts at the first step of it or of
    // any later skill (a skill done before it acted has an empty part there).
    let start = (0..t)
        .find(|&i| rank(trace.skill[i]) >= position)
        .unwrap_or(t);
    let end = (start..t)
        .find(|&i| rank(trace.skill[i]) > position)
        .unwrap_or(t);
    let c0 = (start..end).find(|&i| trace.contact[i]);
    let c1 = (start..end).rev().find(|&i| trace.contact[i]);
    Part {
        start,
        end,
        execution: c0.zip(c1),
    }
}

/// Execution length of each skill of the sequence in one episode (0 when it never touched).
pub fn execution_lengths(trace: &EpisodeTrace) -> Vec<(u16, usize)> {
    trace
        .sequence
        .iter()
        .enumerate()
        .map(|(k, &s)| (s, part(trace, k).execution.map_or(0, |(a, b)| b - a + 1)))
        .collect()
}

/// Progress labels `[T][N]` for one episode. `max_execution[i]` is `M` for skill `i`;
/// `segments[i]` is the number of segments of skill `i`.
pub fn progress(
    trace: &EpisodeTrace,
    num_skills: usize,
    segments: &[usize],
    max_execution: &[usize],
) -> Vec<Vec<f32>> {
    let t = trace.skill.len();
    let mut rho = vec![vec![1.0f32; num_skills]; t];
    for (k, &s) in trace.sequence.iter().enumerate() {
        let i = s as usize;
        let p = part(trace, k);
        for row in rho.iter_mut().take(p.start) {
            row[i] = 0.0;
        }
        let Some((c0, c1)) = p.execution else {
            // Nothing to do for this skill in this episode: done from its turn on.
            continue;
        };
        let len = c1 - c0 + 1;
        let m = max_execution[i].max(len) as f32;
        let alpha = 1.0 - len as f32 / m;
        for row in rho.iter_mut().take(c0).skip(p.start) {
            row[i] = alpha;
        }
        // Staged rise: count execution steps per segment, then walk through them.
        let nseg = segments[i].max(1);
        let seg_of = |step: usize| (trace.segment[step] as usize).min(nseg - 1);
        let mut per_seg = vec![0usize; nseg];
        for step in c0..=c1 {
            per_seg[seg_of(step)] += 1;
        }
        let mut bounds = vec![alpha; nseg + 1];
        for j in 0..nseg {
            bounds[j + 1] = bounds[j] + (1.0 - alpha) * per_seg[j] as f32 / len as f32;
        }
        let mut seen = vec![0usize; nseg];
        for (step, row) in rho.iter_mut().enumerate().take(c1 + 1).skip(c0) {
            let j = seg_of(step);
            seen[j] += 1;
            row[i] = bounds[j] + (bounds[j + 1] - bounds[j]) * seen[j] as f32 / per_seg[j] as f32;
        }
        // Post-skill transit and after: done. (Rows start at 1.)
    }
    rho
}

/// Upper progress bounds `α_1 … α_k` of skill `skill`'s `k` segments in one episode, read
/// back from its labels (the last is 1), or `None` where the skill did not act. ProGSS
/// needs them to tell which segment runs, and only the labels know them: the bound of
/// segment `j` is the highest ρ the skill reaches while in it.
pub fn segment_bounds(
    skill_of_step: &[i32],
    segment_of_step: &[i32],
    rho: &[Vec<f32>],
    skill: usize,
    segments: usize,
) -> Option<Vec<f32>> {
    let mut bounds = vec![f32::NEG_INFINITY; segments];
    let mut acted = false;
    for ((&s, &j), row) in skill_of_step.iter().zip(segment_of_step).zip(rho) {
        if s as usize != skill {
            continue;
        }
        acted = true;
        let j = (j.max(0) as usize).min(segments - 1);
        bounds[j] = bounds[j].max(row[skill]);
    }
    if !acted {
        return None;
    }
    // A segment the skill never entered ends where the one before it did.
    let mut floor = 0.0f32;
    for b in bounds.iter_mut() {
        *b = b.max(floor);
        floor = *b;
    }
    *bounds.last_mut()? = 1.0;
    Some(bounds)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace<'a>(
        skill: &'a [u16],
        segment: &'a [u16],
        contact: &'a [bool],
        seq: &'a [u16],
    ) -> EpisodeTrace<'a> {
        EpisodeTrace {
            skill,
            segment,
            contact,
            sequence: seq,
        }
    }

    #[test]
    fn one_skill_pre_execution_post() {
        // Steps: 2 transit, 4 contact, 2 transit. M = 8 → α = 0.5.
        let skill = [0u16; 8];
        let seg = [0u16; 8];
        let contact = [false, false, true, true, true, true, false, false];
        let r = progress(&trace(&skill, &seg, &contact, &[0]), 1, &[1], &[8]);
        let col: Vec<f32> = r.iter().map(|row| row[0]).collect();
        assert_eq!(&col[..2], &[0.5, 0.5]);
        assert!((col[2] - 0.625).abs() < 1e-6);
        assert!((col[5] - 1.0).abs() < 1e-6);
        assert_eq!(&col[6..], &[1.0, 1.0]);
    }

    #[test]
    fn later_skill_is_zero_before_its_turn_and_absent_skill_is_one() {
        let skill = [0u16, 0, 1, 1];
        let seg = [0u16; 4];
        let contact = [true, true, true, true];
        let r = progress(
            &trace(&skill, &seg, &contact, &[0, 1]),
            3,
            &[1, 1, 1],
            &[2, 2, 2],
        );
        assert_eq!(r[0][1], 0.0);
        assert_eq!(r[1][1], 0.0);
        assert!(r[2][1] > 0.0 && r[3][1] == 1.0);
        assert!(
            r.iter().all(|row| row[2] == 1.0),
            "a skill outside the sequence is 1"
        );
    }

    #[test]
    fn segments_rise_in_stages() {
        // 4 execution steps: 1 in segment 0, 3 in segment 1; M = 4 → α = 0.
        let skill = [0u16; 4];
        let seg = [0u16, 1, 1, 1];
        let contact = [true; 4];
        let r = progress(&trace(&skill, &seg, &contact, &[0]), 1, &[2], &[4]);
        assert!((r[0][0] - 0.25).abs() < 1e-6, "segment 0 ends at α₁ = 0.25");
        assert!((r[3][0] - 1.0).abs() < 1e-6);
        assert!(r.windows(2).all(|w| w[1][0] >= w[0][0]), "monotone");
    }

    #[test]
    fn segment_bounds_come_back_from_the_labels() {
        // As in `segments_rise_in_stages`, with a transit step first: α₁ = 0.25, α₂ = 1.
        let skill = [0u16; 5];
        let seg = [0u16, 0, 1, 1, 1];
        let contact = [false, true, true, true, true];
        let r = progress(&trace(&skill, &seg, &contact, &[0]), 1, &[2], &[4]);
        let wide = |v: &[u16]| v.iter().map(|&x| x as i32).collect::<Vec<_>>();
        let b = segment_bounds(&wide(&skill), &wide(&seg), &r, 0, 2).unwrap();
        assert!((b[0] - 0.25).abs() < 1e-6 && b[1] == 1.0, "{b:?}");
        assert_eq!(segment_bounds(&wide(&skill), &wide(&seg), &r, 1, 2), None);
    }

    #[test]
    fn skipped_skill_is_done_from_its_turn() {
        // Skill 0 did nothing (already done); skill 1 acted.
        let skill = [1u16, 1];
        let seg = [0u16; 2];
        let contact = [true, true];
        let r = progress(&trace(&skill, &seg, &contact, &[0, 1]), 2, &[1, 1], &[1, 2]);
        assert_eq!(r[0][0], 1.0);
    }

    #[test]
    fn execution_length_counts_first_to_last_contact() {
        let skill = [0u16; 6];
        let seg = [0u16; 6];
        let contact = [false, true, false, true, false, false];
        assert_eq!(
            execution_lengths(&trace(&skill, &seg, &contact, &[0])),
            vec![(0, 3)]
        );
    }
}
