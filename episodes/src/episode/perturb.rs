//! DART-style perturbations of demonstrations (Laskey et al., 2017): now and then the tool
//! is pushed off the expert's path for a few steps, and the expert, which acts on what it
//! sees, brings it back. Clean demonstrations never show a policy how to return from the
//! small errors it will make itself; these recoveries do. Perturbed steps are flagged in the
//! dataset, and training never uses a chunk that contains one, so a head learns the
//! recovery and never the perturbation.

use serde::{Deserialize, Serialize};
use skill_api::Action;
use skill_api::prelude::SplitMix;

/// Shortest and longest excursion, in control steps.
const EXCURSION_STEPS: (usize, usize) = (8, 24);

/// How demonstrations are perturbed.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Perturbation {
    /// Excursions started per 100 steps on average (0: none).
    pub rate: f32,
    /// Largest offset of the perturbed target from the expert's along each axis, metres
    /// (half of it downward, so that excursions rarely drive the tool into what is below).
    pub max_offset: f32,
}

impl Perturbation {
    pub const NONE: Perturbation = Perturbation {
        rate: 0.0,
        max_offset: 0.0,
    };
}

/// One episode's perturbations, drawn from its own seed.
pub struct Perturber {
    cfg: Perturbation,
    rng: SplitMix,
    left: usize,
    offset: [f32; 3],
}

impl Perturber {
    pub fn new(cfg: Perturbation, seed: u64) -> Perturber {
        Perturber {
            cfg,
            rng: SplitMix::new(seed ^ 0xDA27_0F5E_7B1C_4E11),
            left: 0,
            offset: [0.0; 3],
        }
    }

    /// The action to run this step in place of the expert's `action`, and whether it was
    /// perturbed.
    pub fn apply(&mut self, action: &Action) -> (Action, bool) {
        if self.left == 0 && self.cfg.rate > 0.0 && self.rng.next_f32() < self.cfg.rate / 100.0 {
            let (lo, hi) = EXCURSION_STEPS;
            self.left = lo + self.rng.index(hi - lo + 1);
            let m = self.cfg.max_offset;
            self.offset = [
                self.rng.range(-m, m),
                self.rng.range(-m, m),
                self.rng.range(-0.5 * m, m),
            ];
        }
        if self.left == 0 {
            return (*action, false);
        }
        self.left -= 1;
        let mut a = *action;
        for (p, o) in a.target.pos.iter_mut().zip(self.offset) {
            *p += o;
        }
        (a, true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skill_api::Pose;

    fn still() -> Action {
        Action {
            target: Pose::at([0.1, 0.2, 0.3]),
            suction: 1,
        }
    }

    #[test]
    fn none_never_perturbs() {
        let mut p = Perturber::new(Perturbation::NONE, 7);
        assert!((0..10_000).all(|_| p.apply(&still()) == (still(), false)));
    }

    #[test]
    fn excursions_are_bounded_seeded_and_keep_suction() {
        let cfg = Perturbation {
            rate: 2.0,
            max_offset: 0.03,
        };
        let run = |seed| {
            let mut p = Perturber::new(cfg, seed);
            (0..5_000).map(|_| p.apply(&still())).collect::<Vec<_>>()
        };
        let a = run(3);
        assert_eq!(a, run(3));
        assert_ne!(a, run(4));
        let perturbed = a.iter().filter(|(_, p)| *p).count();
        assert!(perturbed > 200 && perturbed < 3_000, "{perturbed}");
        for (act, p) in &a {
            assert_eq!(act.suction, 1);
            let d: Vec<f32> = (0..3)
                .map(|i| act.target.pos[i] - still().target.pos[i])
                .collect();
            assert_eq!(*p, d.iter().any(|x| *x != 0.0));
            assert!(d.iter().all(|x| x.abs() <= 0.03 + 1e-6));
        }
    }
}
