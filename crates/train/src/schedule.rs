//! Learning-rate schedules: a pure function of the step, so a resumed run
//! needs nothing but the step to continue on the same curve.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
#[derive(Default)]
pub enum Schedule {
    /// The base learning rate throughout.
    #[default]
    Constant,
    /// Multiply by `factor` at each listed step (paper: 200K at 1e-4, then
    /// 100K at 1e-5 is `milestones = [200000]`, `factor = 0.1`).
    Step { milestones: Vec<usize>, factor: f64 },
    /// Linear warm-up from 0 over `warmup` steps, then cosine decay to
    /// `final_fraction` of the base rate at the last step.
    WarmupCosine {
        warmup: usize,
        #[serde(default)]
        final_fraction: f64,
    },
    /// Linear warm-up, then linear decay to `final_fraction`.
    WarmupLinear {
        warmup: usize,
        #[serde(default)]
        final_fraction: f64,
    },
}

impl Schedule {
    /// Each value within its range, the key named.
    pub fn check(&self) -> Result<(), crate::error::InvalidValue> {
        use crate::config::in_range;
        match self {
            Schedule::Constant => Ok(()),
            Schedule::Step { factor, .. } => in_range("schedule.factor", *factor, |x| x > 0.0, "> 0"),
            Schedule::WarmupCosine { final_fraction, .. } | Schedule::WarmupLinear { final_fraction, .. } => {
                in_range("schedule.final_fraction", *final_fraction, |x| (0.0..=1.0).contains(&x), "0 ≤ x ≤ 1")
            }
        }
    }

    /// Learning rate at `step` (0-based) of a run of `total` steps.
    pub fn lr(&self, base: f64, step: usize, total: usize) -> f64 {
        let warm = |warmup: usize| if warmup > 0 && step < warmup { (step + 1) as f64 / warmup as f64 } else { 1.0 };
        let progress = |warmup: usize| {
            let span = total.saturating_sub(warmup).max(1) as f64;
            (step.saturating_sub(warmup) as f64 / span).clamp(0.0, 1.0)
        };
        match self {
            Schedule::Constant => base,
            Schedule::Step { milestones, factor } => base * factor.powi(milestones.iter().filter(|&&m| step >= m).count() as i32),
            Schedule::WarmupCosine { warmup, final_fraction } => {
                if step < *warmup {
                    return base * warm(*warmup);
                }
                let c = 0.5 * (1.0 + (std::f64::consts::PI * progress(*warmup)).cos());
                base * (final_fraction + (1.0 - final_fraction) * c)
            }
            Schedule::WarmupLinear { warmup, final_fraction } => {
                if step < *warmup {
                    return base * warm(*warmup);
                }
                base * (1.0 - (1.0 - final_fraction) * progress(*warmup))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_schedule_is_the_papers() {
        let s = Schedule::Step { milestones: vec![200_000], factor: 0.1 };
        assert_eq!(s.lr(1e-4, 0, 300_000), 1e-4);
        assert_eq!(s.lr(1e-4, 199_999, 300_000), 1e-4);
        assert!((s.lr(1e-4, 200_000, 300_000) - 1e-5).abs() < 1e-12);
    }

    #[test]
    fn warmup_cosine_rises_then_decays_to_the_floor() {
        let s = Schedule::WarmupCosine { warmup: 10, final_fraction: 0.1 };
        assert!((s.lr(1.0, 0, 110) - 0.1).abs() < 1e-12);
        assert!((s.lr(1.0, 9, 110) - 1.0).abs() < 1e-12);
        assert!((s.lr(1.0, 60, 110) - 0.55).abs() < 1e-9);
        assert!((s.lr(1.0, 110, 110) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn warmup_linear_is_linear() {
        let s = Schedule::WarmupLinear { warmup: 0, final_fraction: 0.0 };
        assert!((s.lr(2.0, 50, 100) - 1.0).abs() < 1e-12);
    }
}
