//! ProGSS, the progress-guided skill selector (paper §IV-B), for one skill sequence: run the
//! first skill of the sequence whose progress is still below its threshold.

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
    fn none_when_all_done_and_order_follows_the_sequence() {
        assert_eq!(select(&[0.95, 0.99], &[0, 1], &[0.9, 0.9]), None);
        assert_eq!(select(&[0.0, 0.0], &[1, 0], &[0.9, 0.9]), Some(0));
    }
}
