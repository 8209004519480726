//! ProGSS, the progress-guided skill selector (paper §IV-B): run the first skill of the
//! sequence whose progress is still below its threshold, and within a skill of several
//! segments, the first segment whose upper bound ρ has not reached. For a task demonstrated
//! in several sequences, the sequence is first found from the map of the demonstrations'
//! progress trajectories (Alg. 1, [`SequenceMap`]).

mod map;

use std::sync::Arc;

pub use self::map::{MAP_DIR, SequenceMap};

/// A done skill whose ρ falls this far under its θ is taken up again at the first look,
/// whatever [`Selector::with_redo_after`] asks: after a knock-back ρ_flip reads about 0.35,
/// where a done skill's ρ wavering in a later skill's states reads 0.65–0.97 (flip during
/// pick, pack during push, on the tuning seeds).
pub const UNDONE_BELOW: f32 = 0.4;

/// For this many looks after ProGSS first reaches a skill, a done skill before it is taken
/// up again at the first look under θ, whatever [`Selector::with_redo_after`] asks: a
/// knock-back as pack begins wants pick and flip at once (pack run a few looks more leaves
/// the tool where the flip redo fails), while the hand-backs `redo_after` is for go on for
/// hundreds of steps. At 5 looks of `redo_after` it took the held-out knock-backs from
/// 65/79 back to 72/79 (the paper's rule: 74/79); docs/experiments.md.
pub const REDO_GRACE_LOOKS: usize = 3;

/// ProGSS over one episode, with optional hysteresis: a skill before the one chosen last is
/// taken up again only when its ρ falls below `θ − hysteresis`, while the one chosen last
/// and those after it keep their θ. With `hysteresis = 0` this is the paper's rule exactly.
///
/// Why: an earlier skill's ρ can sit just under its θ in a later skill's states (pack reads
/// 0.87–0.92 while push holds the packed object down), and the plain rule then hands control
/// back and forth every inference. A world change that really undoes a skill (the object
/// knocked off the wall, dropped out of the tote) drops its ρ far below θ, so it is still
/// redone.
///
/// A skill may carry a margin of its own ([`Selector::with_margins`]): a skill added to a
/// trained model by `must expand` learns its progress output on a frozen backbone, and its
/// ρ dips further below θ in the next skill's states than a skill trained with the backbone.
#[derive(Clone, Debug)]
pub struct Selector {
    thresholds: Vec<f32>,
    hysteresis: f32,
    /// Per position: the margin of that skill (the global `hysteresis` unless it has one).
    margins: Vec<f32>,
    /// Per position: the upper progress bound `α_j` of each segment (empty: one segment).
    segment_bounds: Vec<Vec<f32>>,
    /// Position chosen at the last inference (`thresholds.len()` once all were done; 0
    /// before the first, where every skill keeps its θ).
    last: usize,
    /// A task of several sequences: the map of their progress trajectories and the
    /// orderings as positions (shared by every episode's copy).
    sequences: Option<Arc<(SequenceMap, Vec<Vec<usize>>)>>,
    /// The ordering (index into the map's) the last inference followed.
    ordering: Option<usize>,
    /// Looks in a row at which a skill before the one chosen last must read under its
    /// lowered θ before it is taken up again (1: at the first, the paper's rule).
    redo_after: usize,
    /// Per position: the looks in a row it has read so, while ranked before the last.
    below: Vec<usize>,
    /// The furthest position chosen yet in this episode, and the looks since it was
    /// first chosen (`redo_after` waits only past [`REDO_GRACE_LOOKS`] of them). Positions
    /// are the task's sequence order, so in a task of several sequences the grace follows
    /// the first listed ordering, not the one ProGSS follows.
    furthest: Option<usize>,
    since_furthest: usize,
}

impl Selector {
    pub fn new(thresholds: Vec<f32>, hysteresis: f32) -> Self {
        let n = thresholds.len();
        Selector {
            thresholds,
            hysteresis,
            margins: vec![hysteresis; n],
            segment_bounds: vec![Vec::new(); n],
            last: 0,
            sequences: None,
            ordering: None,
            redo_after: 1,
            below: vec![0; n],
            furthest: None,
            since_furthest: 0,
        }
    }

    /// The same, taking a skill before the one chosen last up again only once its ρ has
    /// read under `θ − margin` at `looks` looks in a row (1: the paper's rule).
    ///
    /// Why: a done skill's ρ can waver across its θ from one look to the next in a later
    /// skill's states, and the plain rule then hands control back at every other look
    /// (flip and pick, pack and push alternating for hundreds of steps). A world change
    /// that undoes a skill keeps its ρ down, so it is still redone, a few looks later, and
    /// one that drops a done skill's ρ [`UNDONE_BELOW`] under its θ at once. For the first
    /// [`REDO_GRACE_LOOKS`] looks after ProGSS first reaches a skill the paper's rule holds.
    ///
    /// The closed loop's default is 5 (`eval --redo-after`, `SHIPPED_REDO_AFTER`): it lifted
    /// three MuST draws' main job from 330 to 346 of 360 tuning episodes and from 445 to 464
    /// of 480 held-out ones, with the held-out disturbed episodes at 303/318 (305 at the
    /// paper's rule); on two fresh seed sets the gain held (222 against 208 of 240) with the
    /// disturbed level; docs/experiments.md.
    pub fn with_redo_after(mut self, looks: usize) -> Self {
        self.redo_after = looks.max(1);
        self
    }

    /// Looks in a row before a done skill is taken up again.
    pub fn redo_after(&self) -> usize {
        self.redo_after
    }

    /// The same for a task of several sequences: each choice follows the ordering of the
    /// demonstrated progress point nearest ρ (Alg. 1). The map's skills are the positions.
    pub fn with_sequences(mut self, map: SequenceMap) -> Self {
        assert_eq!(
            map.skills.len(),
            self.thresholds.len(),
            "one value per position"
        );
        let positions = map.positions();
        self.sequences = Some(Arc::new((map, positions)));
        self
    }

    /// The ordering the last choice followed, as positions (a task of several sequences).
    pub fn ordering(&self) -> Option<&[usize]> {
        let s = self.sequences.as_ref()?;
        Some(&s.1[self.ordering?])
    }

    /// The same, with the margin of the skill at position `k` raised to `margins[k]` where
    /// that is larger than the global hysteresis.
    pub fn with_margins(mut self, margins: Vec<f32>) -> Self {
        assert_eq!(
            margins.len(),
            self.thresholds.len(),
            "one entry per position"
        );
        self.margins = margins
            .into_iter()
            .map(|m| m.max(self.hysteresis))
            .collect();
        self
    }

    /// Hysteresis margin per position of the sequence.
    pub fn margins(&self) -> &[f32] {
        &self.margins
    }

    /// The same, telling segments apart with `bounds[k]`, the segment bounds of the skill
    /// at position `k` (empty for a skill of one segment).
    pub fn with_segments(mut self, bounds: Vec<Vec<f32>>) -> Self {
        assert_eq!(
            bounds.len(),
            self.thresholds.len(),
            "one entry per position"
        );
        self.segment_bounds = bounds;
        self
    }

    /// Termination threshold θ per position of the sequence.
    pub fn thresholds(&self) -> &[f32] {
        &self.thresholds
    }

    /// Hysteresis margin (0: the paper's rule).
    pub fn hysteresis(&self) -> f32 {
        self.hysteresis
    }

    /// Segment of the skill at position `k` that runs at progress `rho`: the first `j` with
    /// `ρ < min(θ, α_j)` (the paper's rule), or `None` for a skill of one segment.
    pub fn segment(&self, k: usize, rho: f32) -> Option<usize> {
        let bounds = &self.segment_bounds[k];
        if bounds.is_empty() {
            return None;
        }
        let theta = self.thresholds[k];
        let j = bounds.iter().position(|&a| rho < theta.min(a));
        // Past every bound below θ (a skill taken up again near its end): its last segment.
        Some(j.unwrap_or(bounds.len() - 1))
    }

    /// Choose from `progress` (ρ per position of the sequence): the position to run, or
    /// `None` when every skill is done.
    pub fn select(&mut self, progress: &[f32]) -> Option<usize> {
        let order: Vec<usize> = match &self.sequences {
            Some(s) => {
                let tau = s.0.nearest(progress);
                self.ordering = Some(tau);
                s.1[tau].clone()
            }
            None => (0..progress.len()).collect(),
        };
        // A skill before the one chosen last (in this order; every skill once all were
        // done) is taken up again only below θ − its margin.
        let last_rank = order
            .iter()
            .position(|&k| k == self.last)
            .unwrap_or(order.len());
        // Counting looks since ProGSS first reached the furthest skill chosen yet.
        self.since_furthest += 1;
        let in_grace = self.since_furthest <= REDO_GRACE_LOOKS;
        let thresholds: Vec<f32> = order
            .iter()
            .enumerate()
            .map(|(rank, &k)| {
                let theta = self.thresholds[k];
                if rank >= last_rank {
                    self.below[k] = 0;
                    return theta;
                }
                let lowered = theta - self.margins[k];
                self.below[k] = if progress[k] < lowered {
                    self.below[k] + 1
                } else {
                    0
                };
                // Taken up now within the grace, after `redo_after` looks under, or on a deep
                // fall: a world change, where the skill running meanwhile acts on a world it
                // was not shown (a knock-back leaves pick grasping at a box on the wall).
                if in_grace
                    || self.below[k] >= self.redo_after
                    || progress[k] < theta - UNDONE_BELOW
                {
                    lowered
                } else {
                    // Not yet under it long enough: still done.
                    f32::NEG_INFINITY
                }
            })
            .collect();
        let chosen = select(progress, &order, &thresholds).map(|r| order[r]);
        if let Some(c) = chosen
            && self.furthest.is_none_or(|f| c > f)
        {
            self.furthest = Some(c);
            self.since_furthest = 0;
        }
        self.last = chosen.unwrap_or(self.thresholds.len());
        chosen
    }
}

/// Position in `sequence` of the skill to run, or `None` when every skill is done.
/// `progress[sequence[k]]` is the estimate for the k-th skill; `thresholds[k]` its θ.
pub fn select(progress: &[f32], sequence: &[usize], thresholds: &[f32]) -> Option<usize> {
    sequence
        .iter()
        .zip(thresholds)
        .position(|(&i, &theta)| progress[i] < theta)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn picks_the_first_skill_below_threshold() {
        // The paper's example: progress (1, 0.2, 0, 1), θ = 0.9 → the second skill.
        assert_eq!(
            select(&[1.0, 0.2, 0.0, 1.0], &[0, 1, 2, 3], &[0.9; 4]),
            Some(1)
        );
    }

    #[test]
    fn redoes_an_undone_skill_and_skips_a_done_one() {
        // Flip fell back below threshold (the object was put back on the wall): redo it.
        assert_eq!(
            select(&[0.3, 1.0, 1.0, 0.0], &[0, 1, 2, 3], &[0.9; 4]),
            Some(0)
        );
        // The object starts pickable: flip is already done, so pick runs first.
        assert_eq!(
            select(&[0.95, 0.0, 0.0, 0.0], &[0, 1, 2, 3], &[0.9; 4]),
            Some(1)
        );
    }

    #[test]
    fn with_redo_after_a_done_skill_must_read_under_theta_at_looks_in_a_row() {
        // Flip done, pick running: flip's ρ wavers under θ at single looks and stays
        // passed; under it at three looks in a row, it is taken up again.
        let mut s = Selector::new(vec![0.97, 0.97], 0.0).with_redo_after(3);
        assert_eq!(s.select(&[0.99, 0.0]), Some(1));
        // The first looks after pick is reached keep the paper's rule.
        assert_eq!(s.select(&[0.85, 0.0]), Some(0));
        for _ in 1..REDO_GRACE_LOOKS {
            s.select(&[0.99, 0.0]);
        }
        assert_eq!(s.select(&[0.99, 0.0]), Some(1));
        assert_eq!(s.select(&[0.85, 0.1]), Some(1));
        assert_eq!(s.select(&[0.98, 0.1]), Some(1));
        assert_eq!(s.select(&[0.85, 0.2]), Some(1));
        assert_eq!(s.select(&[0.90, 0.2]), Some(1));
        assert_eq!(s.select(&[0.88, 0.2]), Some(0));
        // A deep fall (a knock-back) is taken up at the first look, past the grace too.
        let mut s = Selector::new(vec![0.97, 0.97], 0.0).with_redo_after(3);
        for _ in 0..=REDO_GRACE_LOOKS {
            assert_eq!(s.select(&[0.99, 0.0]), Some(1));
        }
        assert_eq!(s.select(&[0.35, 0.1]), Some(0));
        // The paper's rule hands control back at the first dip.
        let mut plain = Selector::new(vec![0.97, 0.97], 0.0);
        assert_eq!(plain.select(&[0.99, 0.0]), Some(1));
        assert_eq!(plain.select(&[0.85, 0.1]), Some(0));
        assert_eq!(plain.redo_after(), 1);
    }

    #[test]
    fn a_skill_of_its_own_margin_is_taken_up_again_only_below_it() {
        // center (margin 0.4) done, pick running: center's ρ dips to 0.7 and stays passed;
        // pick keeps the paper's rule, and a real undo (0.3) sends ProGSS back to center.
        let mut s = Selector::new(vec![0.97, 0.97], 0.0).with_margins(vec![0.4, 0.0]);
        assert_eq!(s.select(&[0.3, 0.0]), Some(0));
        assert_eq!(s.select(&[0.99, 0.1]), Some(1));
        assert_eq!(s.select(&[0.7, 0.2]), Some(1));
        assert_eq!(s.select(&[0.3, 0.2]), Some(0));
        assert_eq!(s.margins(), [0.4, 0.0]);
        // Without its margin the dip hands control back.
        let mut plain = Selector::new(vec![0.97, 0.97], 0.0);
        plain.select(&[0.99, 0.1]);
        assert_eq!(plain.select(&[0.7, 0.2]), Some(0));
    }

    #[test]
    fn hysteresis_keeps_a_later_skill_until_an_earlier_one_really_falls_back() {
        let mut plain = Selector::new(vec![0.97; 3], 0.0);
        let mut sticky = Selector::new(vec![0.97; 3], 0.15);
        // Skill 1 is done, skill 2 has begun; skill 1's estimate then wobbles just under θ.
        for s in [&mut plain, &mut sticky] {
            assert_eq!(s.select(&[1.0, 0.99, 0.1]), Some(2));
        }
        assert_eq!(plain.select(&[1.0, 0.9, 0.2]), Some(1));
        assert_eq!(sticky.select(&[1.0, 0.9, 0.2]), Some(2));
        // A real setback (ρ far below θ) is redone, and the redone skill runs to its full θ.
        assert_eq!(sticky.select(&[1.0, 0.3, 0.2]), Some(1));
        assert_eq!(sticky.select(&[1.0, 0.9, 0.2]), Some(1));
        assert_eq!(sticky.select(&[1.0, 0.98, 0.2]), Some(2));
        // Once all are done, a skill is taken up again only below θ − hysteresis.
        assert_eq!(sticky.select(&[1.0, 1.0, 0.98]), None);
        assert_eq!(sticky.select(&[1.0, 1.0, 0.9]), None);
        assert_eq!(sticky.select(&[1.0, 1.0, 0.5]), Some(2));
    }

    #[test]
    fn segments_run_in_order_of_their_bounds() {
        // Push's orientation ends at ρ = 0.6, its position at 1; θ = 0.97.
        let s = Selector::new(vec![0.9, 0.97], 0.0).with_segments(vec![vec![], vec![0.6, 1.0]]);
        assert_eq!(s.segment(0, 0.5), None, "a skill of one segment");
        assert_eq!(s.segment(1, 0.0), Some(0));
        assert_eq!(s.segment(1, 0.59), Some(0));
        assert_eq!(s.segment(1, 0.6), Some(1));
        assert_eq!(s.segment(1, 0.96), Some(1));
    }

    fn map() -> SequenceMap {
        // Flip first: flip rises, then pick, then pack; pick first: pick, pack, then flip.
        SequenceMap {
            task: "m".into(),
            skills: vec!["flip".into(), "pick".into(), "pack".into()],
            orderings: vec![
                vec!["flip".into(), "pick".into(), "pack".into()],
                vec!["pick".into(), "pack".into(), "flip".into()],
            ],
            points: vec![
                vec![0.3, 0.0, 0.0],
                vec![1.0, 0.5, 0.0],
                vec![1.0, 1.0, 0.5],
                vec![0.0, 0.3, 0.0],
                vec![0.0, 1.0, 0.5],
                vec![0.5, 1.0, 1.0],
            ],
            ordering_of: vec![0, 0, 0, 1, 1, 1],
        }
    }

    #[test]
    fn several_sequences_follow_the_nearest_demonstrated_trajectory() {
        let mut s = Selector::new(vec![0.9; 3], 0.0).with_sequences(map());
        // Nearer the flip-first start: flip; nearer the pick-first one: pick.
        assert_eq!(s.select(&[0.25, 0.1, 0.0]), Some(0));
        assert_eq!(s.ordering(), Some(&[0, 1, 2][..]));
        assert_eq!(s.select(&[0.05, 0.3, 0.0]), Some(1));
        assert_eq!(s.ordering(), Some(&[1, 2, 0][..]));
        // Picked and packed first: flip comes last, although its ρ is the lowest.
        assert_eq!(s.select(&[0.1, 1.0, 0.95]), Some(0));
        // Flipped and picked first: pack, not the one sequence's first below θ.
        assert_eq!(s.select(&[1.0, 0.95, 0.4]), Some(2));
        assert_eq!(s.select(&[0.95, 0.95, 0.95]), None);
        // One sequence keeps no ordering.
        assert_eq!(Selector::new(vec![0.9; 3], 0.0).ordering(), None);
    }

    #[test]
    fn the_nearest_point_is_found_and_ties_go_to_the_first() {
        let m = map();
        assert_eq!(m.nearest(&[0.0, 0.31, 0.0]), 1);
        assert_eq!(m.nearest(&[1.0, 0.55, 0.0]), 0);
        assert_eq!(
            m.nearest(&[0.15, 0.15, 0.0]),
            0,
            "equidistant: the first listed"
        );
        assert_eq!(m.positions(), [vec![0, 1, 2], vec![1, 2, 0]]);
    }

    #[test]
    fn none_when_all_done_and_order_follows_the_sequence() {
        assert_eq!(select(&[0.95, 0.99], &[0, 1], &[0.9, 0.9]), None);
        assert_eq!(select(&[0.0, 0.0], &[1, 0], &[0.9, 0.9]), Some(0));
    }
}
