//! Which motors are broken, from the transitions alone (issue 14): the damage vector under which
//! the damage-conditioned ensemble best explains the last window of (state, action, next state).
//!
//! - A fixed candidate set of damage vectors (healthy, each motor at 0, each motor weak, pairs).
//!   A dead and a locked motor both read 0 in the damage vector, so the estimate names the motor,
//!   not the mode.
//! - Each new transition is scored once under every candidate (the ensemble as an equal-weight
//!   Gaussian mixture over its members); the window's log-likelihood is the sum over its
//!   transitions, and the posterior over candidates is its softmax after a prior that charges
//!   each damaged motor `damage_prior_nats` (the simpler diagnosis wins ties), each one beyond
//!   the first `extra_motor_prior_nats` more, and each weak one `weak_prior_nats` more.
//! - A generalised likelihood-ratio test with an unknown change time guards the estimate (the
//!   windowed form of CUSUM): each candidate is scored as "the held estimate until some step of
//!   the window, this candidate since", at the best such step. The estimate changes when a
//!   candidate beats the held one by `switch_nats`; the transitions before the change step then
//!   leave the window, since they belong to the old regime. That is the change detector: a new
//!   fault, or a heal (healthy is a candidate), switches it. Scoring the whole window instead
//!   lets a window that straddles the fault (healthy, then dead) be explained best by an
//!   in-between candidate: a dead motor was first named weak (results/identify/all-motors.md).
//!   Each transition's ratio counts at most `evidence_clip_nats` toward the test, so a few badly
//!   predicted transitions cannot switch it; the candidate that takes over is then the one of
//!   highest (unclipped) likelihood since the change step.
//! - The evidence for a change must span `min_change_steps` transitions (a stride of the gait),
//!   so a misfit that follows the gait's phase is not taken for a fault.
//! - Within a regime the estimate is refined when another candidate explains the whole window
//!   (the regime's transitions, up to `window`) better than the held one by `switch_nats`: a
//!   motor first taken for weak on the few transitions after the change turns out dead.
//!
//! The math sees no bus and no sim: [`TransitionLikelihood`] is the model, [`DamageEstimator`]
//! the state. What the estimator cannot know: for a motor the model never saw damaged, the damage
//! vector's entry was constant in training, so the model's response to it is an extrapolation.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::model::{FastEnsemble, ModelError};

/// A damage vector: 1 healthy, 0 dead or locked, k weak(k); one entry per motor of the robot.
pub type DamageVector = Vec<f32>;

/// `[identify]`: the candidate set and the test.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentifyConfig {
    /// Transitions in the window (25 = 1 s at 25 Hz).
    pub window: usize,
    /// Weak factors tried for each single motor.
    pub weak_levels: Vec<f64>,
    /// Also try every pair of motors at 0.
    pub pairs: bool,
    /// How much better (log posterior, nats, since the best change step in the window) a
    /// candidate must explain the transitions than the held estimate before the estimate changes.
    pub switch_nats: f64,
    /// Bound on one transition's share of the change evidence, nats: each transition's
    /// log-likelihood ratio (candidate against the held estimate) is clipped to +-this before
    /// the change test sums it, so at least `switch_nats` / this transitions must agree before
    /// the estimate changes. A learned model's ratios are heavy-tailed: unclipped, one or two
    /// badly predicted transitions (a foot strike) switched the estimate and back, up to 50 times
    /// in 8 s (results/identify/change-point). Which candidate then takes over is decided on the
    /// unclipped likelihoods.
    pub evidence_clip_nats: f64,
    /// Fewest transitions the evidence for a change (or a refinement) must span: one stride of
    /// the gait (the quadruped's 3 Hz trot is ~8 control steps at 25 Hz). A misfit that depends on
    /// the gait's phase (one diagonal pair in stance) then averages out, where a fault persists;
    /// over 4 transitions a dead motor 5 and "5 and 7 dead" took turns, 17-26 times in 8 s.
    pub min_change_steps: usize,
    /// Extra log prior per weak motor, nats: the model was trained on dead (0) and healthy (1)
    /// entries only, so a weak level is an interpolation of its input, charged beyond
    /// `damage_prior_nats` so that dead wins where the two explain the transitions alike. On the
    /// unseen motors 0, 5, 6 dead (the mirror model, 15 trials) the exact vector was named within
    /// 1 s in 11 trials at 0 and 14 at 5 (results/identify/change-point/variants); on all eight
    /// dead motors (40 trials) in 36 at 5 and 40 at 10, with the extra motor prior at 7
    /// (results/identify/priors). It works against naming a weak motor.
    pub weak_prior_nats: f64,
    /// Log prior per damaged motor, nats: a candidate with k damaged motors starts k times this
    /// below healthy. It breaks ties toward the simpler diagnosis: a model that never saw a motor
    /// damaged barely responds to that motor's entry, so "motor 1 dead" and "motors 1 and 3
    /// dead" explain a dead motor 1 equally well without it (measured on the shipped model).
    pub damage_prior_nats: f64,
    /// Extra log prior per damaged motor beyond the first, nats: charged on top of
    /// `damage_prior_nats`, so that a second motor must be earned without making a first one
    /// slower to name. A fine-tuned model that saw a motor damaged only in mirror images
    /// explains its mirror partner's damage a little too: with motor 5 dead the estimate flipped
    /// between "5 dead" and "5 and 7 dead" on 3 of 5 seeds at 0. Raising `damage_prior_nats`
    /// instead (to 12) delayed the naming of single motors (results/identify/priors).
    pub extra_motor_prior_nats: f64,
}

impl Default for IdentifyConfig {
    fn default() -> Self {
        Self {
            window: 25,
            weak_levels: vec![0.3],
            pairs: true,
            switch_nats: 10.0,
            evidence_clip_nats: 4.0,
            min_change_steps: 8,
            weak_prior_nats: 10.0,
            damage_prior_nats: 5.0,
            extra_motor_prior_nats: 7.0,
        }
    }
}

impl IdentifyConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.window == 0 {
            return Err("`window` must be at least 1".into());
        }
        if let Some(k) = self.weak_levels.iter().find(|k| !(**k > 0.0 && **k < 1.0)) {
            return Err(format!(
                "`weak_levels`: {k} is not strictly between 0 and 1"
            ));
        }
        if !(self.switch_nats.is_finite() && self.switch_nats >= 0.0) {
            return Err("`switch_nats` must be finite and non-negative".into());
        }
        if self.evidence_clip_nats.is_nan() || self.evidence_clip_nats <= 0.0 {
            return Err("`evidence_clip_nats` must be positive (inf: no clipping)".into());
        }
        if self.min_change_steps == 0 || self.min_change_steps > self.window {
            return Err(format!(
                "`min_change_steps` must be between 1 and `window` ({})",
                self.window
            ));
        }
        if !(self.weak_prior_nats.is_finite() && self.weak_prior_nats >= 0.0) {
            return Err("`weak_prior_nats` must be finite and non-negative".into());
        }
        if !(self.damage_prior_nats.is_finite() && self.damage_prior_nats >= 0.0) {
            return Err("`damage_prior_nats` must be finite and non-negative".into());
        }
        if !(self.extra_motor_prior_nats.is_finite() && self.extra_motor_prior_nats >= 0.0) {
            return Err("`extra_motor_prior_nats` must be finite and non-negative".into());
        }
        Ok(())
    }

    /// For a robot with `motors` motors: healthy first, then each motor at 0, each motor at
    /// each weak level, then the pairs.
    pub fn candidates(&self, motors: usize) -> Vec<DamageVector> {
        let healthy = vec![1.0; motors];
        let mut out = vec![healthy.clone()];
        for motor in 0..motors {
            let mut v = healthy.clone();
            v[motor] = 0.0;
            out.push(v);
        }
        for &k in &self.weak_levels {
            for motor in 0..motors {
                let mut v = healthy.clone();
                v[motor] = k as f32;
                out.push(v);
            }
        }
        if self.pairs {
            for a in 0..motors {
                for b in a + 1..motors {
                    let mut v = healthy.clone();
                    v[a] = 0.0;
                    v[b] = 0.0;
                    out.push(v);
                }
            }
        }
        out
    }
}

/// A model's log-likelihood of one observed transition under each candidate damage vector.
pub trait TransitionLikelihood {
    fn log_likelihoods(
        &self,
        state: &[f32],
        action: &[f32],
        next: &[f32],
        candidates: &[DamageVector],
    ) -> Result<Vec<f64>, ModelError>;
}

impl TransitionLikelihood for FastEnsemble {
    /// The ensemble as an equal mixture of its members' diagonal Gaussians over the next state.
    fn log_likelihoods(
        &self,
        state: &[f32],
        action: &[f32],
        next: &[f32],
        candidates: &[DamageVector],
    ) -> Result<Vec<f64>, ModelError> {
        let (members, rows) = (self.members(), candidates.len());
        let total = members * rows;
        let states: Vec<f32> = (0..total).flat_map(|_| state.iter().copied()).collect();
        let actions: Vec<f32> = (0..total).flat_map(|_| action.iter().copied()).collect();
        let contexts: Vec<f32> = (0..members)
            .flat_map(|_| candidates.iter().flatten().copied())
            .collect();
        let prediction = self.predict(&states, &contexts, &actions, rows)?;
        let d = state.len();
        let variance = prediction.variance.ok_or_else(|| {
            ModelError::Config("damage identification needs a probabilistic model".into())
        })?;
        let member_ll = |b: usize, c: usize| -> f64 {
            let at = (b * rows + c) * d;
            let (mean, var) = (&prediction.mean_next[at..at + d], &variance[at..at + d]);
            next.iter()
                .zip(mean)
                .zip(var)
                .map(|((&y, &m), &v)| {
                    let v = (v as f64).max(1e-8);
                    -0.5 * ((y as f64 - m as f64).powi(2) / v + v.ln() + std::f64::consts::TAU.ln())
                })
                .sum()
        };
        Ok((0..rows)
            .map(|c| {
                let lls: Vec<f64> = (0..members).map(|b| member_ll(b, c)).collect();
                log_mean_exp(&lls)
            })
            .collect())
    }
}

/// Whether two damage vectors break the same motors, at any level (dead, locked or weak): the
/// "right motors" of the identification record.
pub fn same_motors_broken(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(&x, &y)| (x < 1.0) == (y < 1.0))
}

/// Index of the largest value (the last of equals).
fn argmax(values: &[f64]) -> usize {
    (0..values.len())
        .max_by(|&a, &b| values[a].total_cmp(&values[b]))
        .expect("at least one candidate")
}

fn log_mean_exp(values: &[f64]) -> f64 {
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    max + (values.iter().map(|v| (v - max).exp()).sum::<f64>() / values.len() as f64).ln()
}

/// What the estimator believes after a transition.
#[derive(Debug, Clone, PartialEq)]
pub struct DamageEstimate {
    /// The held estimate (changes only through the likelihood-ratio test).
    pub vector: DamageVector,
    /// Index of the held estimate in the candidate set.
    pub candidate: usize,
    /// Posterior over the candidates given the window, same order. The window holds the
    /// transitions since the last change step, up to `window` of them.
    pub probabilities: Vec<f64>,
    /// Per motor: expected damage under the posterior (sum over candidates of P x (1 - entry)).
    pub motor_damage: Vec<f64>,
    /// Window log posterior of the best candidate minus that of the runner-up, nats.
    pub margin: f64,
    /// Transitions since the held estimate last changed (or since the start).
    pub steps_since_change: u64,
    /// The estimate changed with this transition.
    pub changed: bool,
    /// Transitions in the window.
    pub window_fill: usize,
}

/// The running estimate: a window of per-transition log-likelihoods per candidate.
pub struct DamageEstimator {
    config: IdentifyConfig,
    candidates: Vec<DamageVector>,
    /// Per transition in the window: the log-likelihood under each candidate.
    window: VecDeque<Vec<f64>>,
    /// Sum of `window` per candidate.
    totals: Vec<f64>,
    /// Log prior per candidate.
    prior: Vec<f64>,
    held: usize,
    steps_since_change: u64,
}

impl DamageEstimator {
    /// Starts believing `initial` (e.g. healthy; its length is the robot's motor count); it must
    /// be among the candidates, or is added.
    pub fn new(config: IdentifyConfig, initial: DamageVector) -> Result<Self, String> {
        config.validate()?;
        if initial.is_empty() {
            return Err("the initial damage vector is empty: one entry per motor".into());
        }
        let mut candidates = config.candidates(initial.len());
        let held = match candidates.iter().position(|c| *c == initial) {
            Some(i) => i,
            None => {
                candidates.push(initial);
                candidates.len() - 1
            }
        };
        let totals = vec![0.0; candidates.len()];
        let count =
            |c: &DamageVector, f: fn(f32) -> bool| c.iter().filter(|&&h| f(h)).count() as f64;
        let prior = candidates
            .iter()
            .map(|c| {
                let damaged = count(c, |h| h < 1.0);
                -config.damage_prior_nats * damaged
                    - config.extra_motor_prior_nats * (damaged - 1.0).max(0.0)
                    - config.weak_prior_nats * count(c, |h| h > 0.0 && h < 1.0)
            })
            .collect();
        Ok(Self {
            config,
            candidates,
            window: VecDeque::new(),
            totals,
            prior,
            held,
            steps_since_change: 0,
        })
    }

    /// The robot's motor count (every candidate's length).
    pub fn motor_count(&self) -> usize {
        self.candidates[0].len()
    }

    /// Forgets the window but keeps the held estimate (the robot was reset, not repaired).
    pub fn forget_window(&mut self) {
        self.window.clear();
        self.totals.iter_mut().for_each(|t| *t = 0.0);
    }

    /// Takes in one transition and returns the estimate after it.
    pub fn observe(
        &mut self,
        model: &dyn TransitionLikelihood,
        state: &[f32],
        action: &[f32],
        next: &[f32],
    ) -> Result<DamageEstimate, ModelError> {
        let lls = model.log_likelihoods(state, action, next, &self.candidates)?;
        if let Some(i) = lls.iter().position(|v| v.is_nan()) {
            return Err(ModelError::NotFinite {
                what: "transition log-likelihood",
                index: i,
            });
        }
        self.push(lls);
        Ok(self.estimate())
    }

    fn push(&mut self, lls: Vec<f64>) {
        self.totals.iter_mut().zip(&lls).for_each(|(t, v)| *t += v);
        self.window.push_back(lls);
        if self.window.len() > self.config.window {
            let old = self.window.pop_front().expect("non-empty");
            self.totals.iter_mut().zip(&old).for_each(|(t, v)| *t -= v);
        }
    }

    /// The change detector. Per candidate other than the held one: how much better, in log
    /// posterior, "the held estimate until step `tau` of the window, this candidate from `tau`
    /// on" explains the window than the held estimate alone, at the best `tau`, each
    /// transition's ratio clipped to `evidence_clip_nats`; and that `tau`. No evidence while the
    /// best `tau` is fewer than `min_change_steps` transitions back.
    fn change_evidence(&self) -> Vec<(f64, usize)> {
        let (held, clip) = (self.held, self.config.evidence_clip_nats);
        let n = self.window.len();
        (0..self.candidates.len())
            .map(|c| {
                if c == held {
                    return (0.0, 0);
                }
                let (mut best, mut best_tau, mut suffix) = (f64::NEG_INFINITY, 0, 0.0);
                for (tau, lls) in self.window.iter().enumerate().rev() {
                    suffix += (lls[c] - lls[held]).clamp(-clip, clip);
                    if suffix > best {
                        (best, best_tau) = (suffix, tau);
                    }
                }
                // The best change step must be far enough back: the evidence since it spans
                // `min_change_steps` transitions.
                if n - best_tau < self.config.min_change_steps {
                    return (f64::NEG_INFINITY, best_tau);
                }
                (best + self.prior[c] - self.prior[held], best_tau)
            })
            .collect()
    }

    /// Every candidate's log posterior over the window.
    fn window_scores(&self) -> Vec<f64> {
        self.totals
            .iter()
            .zip(&self.prior)
            .map(|(t, p)| t + p)
            .collect()
    }

    /// The candidate of highest log posterior over the window's transitions from `tau` on.
    fn best_since(&self, tau: usize) -> usize {
        let mut sums = self.prior.clone();
        for lls in self.window.iter().skip(tau) {
            sums.iter_mut().zip(lls).for_each(|(s, v)| *s += v);
        }
        argmax(&sums)
    }

    fn estimate(&mut self) -> DamageEstimate {
        self.steps_since_change += 1;
        let evidence = self.change_evidence();
        let (challenger, &(gain, change_at)) = evidence
            .iter()
            .enumerate()
            .max_by(|a, b| a.1 .0.total_cmp(&b.1 .0))
            .expect("at least one candidate");
        let (chosen, regime_start) = if challenger != self.held && gain > self.config.switch_nats {
            // A change: the candidate that best explains the transitions since the change step
            // (unclipped) takes over, which may be the held one after all.
            (self.best_since(change_at), change_at)
        } else {
            // No change: within the regime, the estimate is refined when another candidate
            // explains the regime's transitions (the window) better by `switch_nats`, e.g. a
            // motor first taken for weak turns out dead.
            let scores = self.window_scores();
            let best = argmax(&scores);
            let refined = self.window.len() >= self.config.min_change_steps
                && scores[best] - scores[self.held] > self.config.switch_nats;
            (if refined { best } else { self.held }, 0)
        };
        let changed = chosen != self.held;
        if changed {
            self.held = chosen;
            self.steps_since_change = 0;
            // The transitions before the change step were the old regime's.
            for _ in 0..regime_start {
                let old = self
                    .window
                    .pop_front()
                    .expect("change step within the window");
                self.totals.iter_mut().zip(&old).for_each(|(t, v)| *t -= v);
            }
        }
        let scores = self.window_scores();
        let mut order: Vec<usize> = (0..scores.len()).collect();
        order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
        let (best, second) = (order[0], order.get(1).copied().unwrap_or(order[0]));
        let max = scores[best];
        let weights: Vec<f64> = scores.iter().map(|t| (t - max).exp()).collect();
        let sum: f64 = weights.iter().sum();
        let probabilities: Vec<f64> = weights.iter().map(|w| w / sum).collect();
        let mut motor_damage = vec![0.0; self.candidates[self.held].len()];
        for (p, candidate) in probabilities.iter().zip(&self.candidates) {
            for (m, &h) in motor_damage.iter_mut().zip(candidate) {
                *m += p * (1.0 - h as f64);
            }
        }
        DamageEstimate {
            vector: self.candidates[self.held].clone(),
            candidate: self.held,
            probabilities,
            motor_damage,
            margin: scores[best] - scores[second],
            steps_since_change: self.steps_since_change,
            changed,
            window_fill: self.window.len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::test_robots::QUADRUPED_MOTORS;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    use super::*;

    /// next = state + gain * (action .* health) + noise: each motor moves its own coordinate,
    /// so the truth is known and every motor can be told apart.
    struct Linear {
        gain: f64,
        noise: f64,
    }

    /// The model every synthetic test draws from and scores with: each transition moves a motor's
    /// coordinate by 0.2 x its action x its health, plus noise of sd 0.02.
    const LINEAR: Linear = Linear {
        gain: 0.2,
        noise: 0.02,
    };

    impl Linear {
        fn step(
            &self,
            state: &[f32],
            action: &[f32],
            health: &DamageVector,
            rng: &mut ChaCha8Rng,
        ) -> Vec<f32> {
            let n = Normal::new(0.0, self.noise).unwrap();
            (0..health.len())
                .map(|i| {
                    state[i]
                        + (self.gain * action[i] as f64 * health[i] as f64 + n.sample(rng)) as f32
                })
                .collect()
        }
    }

    impl TransitionLikelihood for Linear {
        fn log_likelihoods(
            &self,
            state: &[f32],
            action: &[f32],
            next: &[f32],
            candidates: &[DamageVector],
        ) -> Result<Vec<f64>, ModelError> {
            let v = self.noise * self.noise;
            Ok(candidates
                .iter()
                .map(|c| {
                    (0..c.len())
                        .map(|i| {
                            -0.5 * (next[i] as f64
                                - state[i] as f64
                                - self.gain * action[i] as f64 * c[i] as f64)
                                .powi(2)
                                / v
                        })
                        .sum()
                })
                .collect())
        }
    }

    /// Steps `steps` transitions under `truth`; returns the estimates.
    fn run(
        estimator: &mut DamageEstimator,
        model: &Linear,
        truth: &DamageVector,
        steps: usize,
        rng: &mut ChaCha8Rng,
    ) -> Vec<DamageEstimate> {
        let mut state = vec![0.0f32; truth.len()];
        (0..steps)
            .map(|_| {
                let action: Vec<f32> = (0..truth.len()).map(|_| rng.gen_range(-1.0..1.0)).collect();
                let next = model.step(&state, &action, truth, rng);
                let estimate = estimator.observe(model, &state, &action, &next).unwrap();
                state = next;
                estimate
            })
            .collect()
    }

    #[test]
    fn names_a_dead_motor_a_weak_one_and_a_pair_and_switches_back_after_a_heal() {
        let model = LINEAR;
        let config = IdentifyConfig::default();
        assert_eq!(config.candidates(8).len(), 1 + 8 + 8 + 28);
        assert_eq!(config.candidates(12).len(), 1 + 12 + 12 + 66);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut hexapod_motor_11 = vec![1.0; 12];
        hexapod_motor_11[11] = 0.0;
        for truth in [
            vec![1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0],
            vec![1.0, 0.3, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
            vec![0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0],
            // Any robot's size: the twelfth motor of a hexapod.
            hexapod_motor_11,
        ] {
            let mut estimator =
                DamageEstimator::new(config.clone(), vec![1.0; truth.len()]).unwrap();
            let estimates = run(&mut estimator, &model, &truth, 25, &mut rng);
            let first = estimates
                .iter()
                .position(|e| e.vector == truth)
                .unwrap_or_else(|| panic!("{truth:?} never named: {:?}", estimates.last()));
            // A change is detected well within the 25-step (1 s) window.
            assert!(
                first < 10,
                "{truth:?} named after {} transitions",
                first + 1
            );
            // Held from first naming to the end of the window: no flapping. A weak motor keeps
            // its motor but may yield to "dead": `weak_prior_nats` (10) is not below
            // `switch_nats` (10), so a stretch of transitions that weak and dead explain alike
            // is enough for dead to take over (here at the 24th transition). Dead motors, the
            // model's case, were named exactly more often so (results/identify/priors).
            let weak = truth.iter().any(|&h| h > 0.0 && h < 1.0);
            let same = |e: &DamageEstimate| {
                if weak {
                    same_motors_broken(&e.vector, &truth)
                } else {
                    e.vector == truth
                }
            };
            assert!(
                estimates[first..].iter().all(same),
                "{truth:?} lost again: {:?}",
                estimates.iter().map(|e| e.candidate).collect::<Vec<_>>()
            );
            let last = estimates.last().unwrap();
            assert!(
                last.probabilities[last.candidate] > 0.99 && last.margin > config.switch_nats,
                "{last:?}"
            );
            let held = &last.vector;
            for (m, &h) in held.iter().enumerate() {
                assert!(
                    (last.motor_damage[m] - (1.0 - h as f64)).abs() < 0.05,
                    "motor {m}: {:?}",
                    last.motor_damage
                );
            }
            // Healed: back to healthy.
            let healthy = vec![1.0; truth.len()];
            let healed = run(&mut estimator, &model, &healthy, 25, &mut rng);
            assert!(healed.last().unwrap().vector == healthy && healed.iter().any(|e| e.changed));
        }
    }

    /// A fault after a second of healthy transitions: the window straddles it. Scored over the
    /// whole window, "weak" (in between healthy and dead) explains the mix best: it was named
    /// 11 transitions after the fault, and "dead" only after 24. Scored from the change step,
    /// "dead" is named within 10 (the evidence must span `min_change_steps`, 8) and held.
    #[test]
    fn a_fault_in_the_middle_of_the_window_is_named_dead_not_weak_first() {
        let model = LINEAR;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for motor in [0, 6] {
            let healthy = vec![1.0; QUADRUPED_MOTORS];
            let mut dead = healthy.clone();
            dead[motor] = 0.0;
            let mut estimator =
                DamageEstimator::new(IdentifyConfig::default(), healthy.clone()).unwrap();
            let before = run(&mut estimator, &model, &healthy, 40, &mut rng);
            assert!(before.iter().all(|e| e.vector == healthy));
            let after = run(&mut estimator, &model, &dead, 50, &mut rng);
            let changes: Vec<(usize, &DamageVector)> = after
                .iter()
                .enumerate()
                .filter(|(_, e)| e.changed)
                .map(|(i, e)| (i, &e.vector))
                .collect();
            assert!(
                changes.len() == 1 && changes[0].1 == &dead && changes[0].0 < 10,
                "motor {motor}: changes {changes:?}"
            );
        }
    }

    /// A healthy robot whose motor 3 slips for two transitions every 2 s (its action has no
    /// effect, as if dead): each slip is strong evidence for "3 dead" (tens of nats), the 48
    /// transitions between are against it. Unclipped, the change test takes slips for a fault;
    /// with each transition's share clipped, it raises no alarm.
    #[test]
    fn two_slipped_transitions_are_not_a_fault() {
        let model = LINEAR;
        let healthy = vec![1.0; QUADRUPED_MOTORS];
        let mut slipped = healthy.clone();
        slipped[3] = 0.0;
        let changes = |clip: f64, min_steps: usize, weak_prior: f64| {
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let config = IdentifyConfig {
                evidence_clip_nats: clip,
                min_change_steps: min_steps,
                weak_prior_nats: weak_prior,
                ..IdentifyConfig::default()
            };
            let mut estimator = DamageEstimator::new(config, healthy.clone()).unwrap();
            let mut changes = 0;
            for _ in 0..10 {
                let estimates = [
                    run(&mut estimator, &model, &healthy, 48, &mut rng),
                    run(&mut estimator, &model, &slipped, 2, &mut rng),
                ];
                changes += estimates.iter().flatten().filter(|e| e.changed).count();
            }
            changes
        };
        let d = IdentifyConfig::default();
        assert!(
            changes(f64::INFINITY, 1, d.weak_prior_nats) >= 5,
            "the slips are not evidence enough to test this"
        );
        // The clip holds alone. The stride alone does not at a weak prior of 5 (two strong slips
        // outweigh six ordinary transitions); at the default of 10 it happens to hold on these
        // slips, but the clip is what bounds any one transition's weight.
        assert_eq!(changes(d.evidence_clip_nats, 1, d.weak_prior_nats), 0);
        assert!(changes(f64::INFINITY, d.min_change_steps, 5.0) > 0);
        assert_eq!(
            changes(d.evidence_clip_nats, d.min_change_steps, d.weak_prior_nats),
            0
        );
    }

    /// A model under which every transition scores each candidate by a fixed rule: the rule is
    /// the test's truth.
    struct Scripted(Box<dyn Fn(&DamageVector) -> f64>);

    impl TransitionLikelihood for Scripted {
        fn log_likelihoods(
            &self,
            _state: &[f32],
            _action: &[f32],
            _next: &[f32],
            candidates: &[DamageVector],
        ) -> Result<Vec<f64>, ModelError> {
            Ok(candidates.iter().map(|c| (self.0)(c)).collect())
        }
    }

    /// Motor 5 dead explains each transition 3 nats better than healthy, and "5 and 7 dead" a
    /// little better still (the mirror model's confusion, results/identify/priors). Over the
    /// window 0.8 nats a transition more is 20 nats: beyond `switch_nats` (10) plus one
    /// `damage_prior_nats` (5), so the pair is named; with `extra_motor_prior_nats` 7 it is not.
    /// A second motor that explains 1.6 nats a transition more is named despite the extra prior.
    #[test]
    fn a_second_motor_must_be_earned_beyond_the_extra_motor_prior() {
        let healthy = vec![1.0; QUADRUPED_MOTORS];
        let mut five = healthy.clone();
        five[5] = 0.0;
        let mut five_seven = five.clone();
        five_seven[7] = 0.0;
        let held = |pair_gain: f64, extra: f64| {
            let (h, f, fs) = (healthy.clone(), five.clone(), five_seven.clone());
            let model = Scripted(Box::new(move |c| {
                if *c == h {
                    0.0
                } else if *c == f {
                    3.0
                } else if *c == fs {
                    3.0 + pair_gain
                } else {
                    -10.0
                }
            }));
            let config = IdentifyConfig {
                extra_motor_prior_nats: extra,
                ..IdentifyConfig::default()
            };
            let mut estimator = DamageEstimator::new(config, healthy.clone()).unwrap();
            let zeros = vec![0.0; QUADRUPED_MOTORS];
            (0..50)
                .map(|_| {
                    let e = estimator.observe(&model, &zeros, &zeros, &zeros).unwrap();
                    e.vector
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(held(0.8, 0.0).last(), Some(&five_seven));
        let with_prior = held(0.8, 7.0);
        let first = with_prior.iter().position(|v| *v != healthy).unwrap();
        assert!(first < 10, "named after {} transitions", first + 1);
        assert!(
            with_prior[first..].iter().all(|v| *v == five),
            "{with_prior:?}"
        );
        assert_eq!(held(1.6, 7.0).last(), Some(&five_seven));
    }

    #[test]
    fn a_healthy_robot_raises_no_alarm_and_bad_config_is_refused() {
        let model = LINEAR;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut estimator =
            DamageEstimator::new(IdentifyConfig::default(), vec![1.0; QUADRUPED_MOTORS]).unwrap();
        // 5000 transitions = 200 s at 25 Hz.
        let estimates = run(
            &mut estimator,
            &model,
            &vec![1.0; QUADRUPED_MOTORS],
            5000,
            &mut rng,
        );
        assert!(
            estimates.iter().all(|e| !e.changed && e.candidate == 0),
            "false alarm"
        );
        assert_eq!(estimates.last().unwrap().window_fill, 25);
        let defaults = IdentifyConfig::default;
        let refused = [
            IdentifyConfig {
                window: 0,
                ..defaults()
            },
            IdentifyConfig {
                weak_levels: vec![1.5],
                ..defaults()
            },
            IdentifyConfig {
                switch_nats: f64::NAN,
                ..defaults()
            },
            IdentifyConfig {
                evidence_clip_nats: 0.0,
                ..defaults()
            },
            IdentifyConfig {
                min_change_steps: 0,
                ..defaults()
            },
            IdentifyConfig {
                min_change_steps: 26,
                ..defaults()
            },
            IdentifyConfig {
                weak_prior_nats: f64::INFINITY,
                ..defaults()
            },
            IdentifyConfig {
                damage_prior_nats: -1.0,
                ..defaults()
            },
            IdentifyConfig {
                extra_motor_prior_nats: f64::NAN,
                ..defaults()
            },
        ];
        for config in refused {
            assert!(config.validate().is_err(), "{config:?} accepted");
        }
    }

    /// The shipped ensemble on the sim: which single dead motors it names within 1 s of trotting,
    /// from a healthy start. Measured on 2026-12-24 with the shipped model (results/walking-pairs)
    /// and with the one shipped before it (assets/models/quadruped-pe-explore.safetensors), alike:
    /// the four training damages 1, 2, 4 and 7 after 8 transitions each, the least the default
    /// `min_change_steps` allows; the unseen motors 0, 3, 5 and 6 not (the model ignores their
    /// entries: their window log-likelihood equals healthy's to 0.1 nats). Before
    /// `min_change_steps`, the 46k model named them after 2-3 transitions, and the 12k model
    /// (assets/models/quadruped-pe-12k.safetensors) needed 9, 6 and 15 and missed 4.
    #[test]
    fn the_shipped_ensemble_names_training_damages_from_the_sim() {
        use crate::sim::{Damage, EnvConfig, Gait, RobotEnv};
        let model = crate::model::checkpoint::load(std::path::Path::new(
            "assets/models/quadruped-pe.safetensors",
        ))
        .unwrap();
        let ensemble = FastEnsemble::from_model(&model);
        let mut named = Vec::new();
        for motor in 0..QUADRUPED_MOTORS {
            let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
            env.set_damage(Damage::dead(&[motor]).unwrap()).unwrap();
            let gait = Gait::for_env(&env).unwrap();
            let mut observation = env.reset(11);
            let mut estimator =
                DamageEstimator::new(IdentifyConfig::default(), vec![1.0; QUADRUPED_MOTORS])
                    .unwrap();
            let mut first = None;
            for step in 0..25u64 {
                let action: Vec<f32> = gait.action_at(step).iter().map(|&a| a as f32).collect();
                let result = env.step(&gait.action_at(step)).unwrap();
                let state: Vec<f32> = observation.state.iter().map(|&v| v as f32).collect();
                let next: Vec<f32> = result.observation.state.iter().map(|&v| v as f32).collect();
                let estimate = estimator
                    .observe(&ensemble, &state, &action, &next)
                    .unwrap();
                if first.is_none()
                    && estimate.vector[motor] == 0.0
                    && estimate.vector.iter().filter(|&&h| h < 1.0).count() == 1
                {
                    first = Some(step + 1);
                }
                if result.done {
                    break;
                }
                observation = result.observation;
            }
            let (totals, held) = (&estimator.totals, estimator.held);
            println!(
                "motor {motor} dead: named after {first:?} transitions; window log-likelihood healthy {:.1}, truth {:.1}; held {:?}",
                totals[0], totals[1 + motor], estimator.candidates[held]
            );
            named.push(first);
        }
        for motor in [1, 2, 4, 7] {
            assert!(
                named[motor].is_some_and(|n| n <= 8),
                "training damage {motor}:dead not named within 8 transitions: {named:?}"
            );
        }
    }
}
