//! Motor damage: which motors are broken and how, the spec syntax used everywhere
//! (`none`, `3`, `3:dead,5:locked,1:weak=0.5`), and the damage-case sets shipped in `configs/`.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// How one motor is broken.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MotorFault {
    /// Delivers no torque whatever the command; the joint swings freely (the paper's failing motor).
    Dead,
    /// Blocked: the joint is held at the angle it had when the fault began, and the motor gives no torque.
    Locked,
    /// Delivers only the given fraction, in (0, 1), of the commanded torque.
    Weak(f64),
}

impl MotorFault {
    /// The motor's entry in the damage vector: 1 = healthy, 0 = dead or locked, k for weak(k).
    pub fn health(self) -> f64 {
        match self {
            MotorFault::Dead | MotorFault::Locked => 0.0,
            MotorFault::Weak(k) => k,
        }
    }

    /// Fraction of the commanded torque the motor still delivers.
    pub fn torque_scale(self) -> f64 {
        self.health()
    }
}

impl fmt::Display for MotorFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MotorFault::Dead => write!(f, "dead"),
            MotorFault::Locked => write!(f, "locked"),
            MotorFault::Weak(k) => write!(f, "weak={k}"),
        }
    }
}

/// Why a damage spec was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DamageSpecError {
    #[error("damage spec is empty (use `none` for a healthy robot)")]
    Empty,
    #[error("motor index `{0}` in damage spec is not a number (motors are numbered from 0)")]
    BadIndex(String),
    #[error("unknown motor index {motor}: the robot has motors 0..{max}", max = motors - 1)]
    UnknownMotor { motor: usize, motors: usize },
    #[error("unknown fault mode `{mode}` for motor {motor} (expected dead, locked or weak=K)")]
    UnknownMode { motor: usize, mode: String },
    #[error("weak factor `{value}` for motor {motor} must be a number strictly between 0 and 1")]
    BadWeakFactor { motor: usize, value: String },
    #[error("motor {0} appears more than once in the damage spec")]
    Duplicate(usize),
}

/// The damage state of the whole robot: a fault for some motors, the others healthy.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Damage {
    faults: BTreeMap<usize, MotorFault>,
}

impl Damage {
    /// A healthy robot.
    pub fn none() -> Self {
        Self::default()
    }

    /// The given motors dead, the others healthy.
    pub fn dead(motors: &[usize]) -> Result<Self, DamageSpecError> {
        let mut damage = Self::none();
        for &motor in motors {
            damage.set(motor, Some(MotorFault::Dead))?;
        }
        Ok(damage)
    }

    /// Sets (`Some`) or heals (`None`) one motor's fault.
    /// The motor index is checked against a robot where the damage is applied
    /// ([`Damage::check_motors`]): a damage spec does not know which robot it is for.
    pub fn set(&mut self, motor: usize, fault: Option<MotorFault>) -> Result<(), DamageSpecError> {
        if let Some(MotorFault::Weak(k)) = fault {
            if !(k > 0.0 && k < 1.0) {
                return Err(DamageSpecError::BadWeakFactor {
                    motor,
                    value: k.to_string(),
                });
            }
        }
        match fault {
            Some(fault) => self.faults.insert(motor, fault),
            None => self.faults.remove(&motor),
        };
        Ok(())
    }

    pub fn fault(&self, motor: usize) -> Option<MotorFault> {
        self.faults.get(&motor).copied()
    }

    pub fn is_healthy(&self) -> bool {
        self.faults.is_empty()
    }

    /// The broken motors and their faults, by motor index.
    pub fn faults(&self) -> impl Iterator<Item = (usize, MotorFault)> + '_ {
        self.faults.iter().map(|(&m, &f)| (m, f))
    }

    /// Whether every broken motor is one of a robot's `motors` (numbered 0..motors).
    pub fn check_motors(&self, motors: usize) -> Result<(), DamageSpecError> {
        match self.faults.keys().find(|&&motor| motor >= motors) {
            Some(&motor) => Err(DamageSpecError::UnknownMotor { motor, motors }),
            None => Ok(()),
        }
    }

    /// The paper's damage vector for a robot with `motors` motors: 1 = healthy, 0 = damaged
    /// (weak(k) gives k). Faults of motors the robot lacks are left out; [`Self::check_motors`]
    /// refuses them where a damage enters.
    pub fn health_vector(&self, motors: usize) -> Vec<f64> {
        let mut health = vec![1.0; motors];
        for (motor, fault) in self.faults() {
            if let Some(h) = health.get_mut(motor) {
                *h = fault.health();
            }
        }
        health
    }

    /// The damage a damage vector stands for, as far as it can tell: 0 is read as a dead motor
    /// (a locked one also reads 0), a value in (0, 1) as weak, anything else as healthy.
    pub fn from_health_vector(health: &[f64]) -> Self {
        let mut damage = Self::none();
        for (motor, &h) in health.iter().enumerate() {
            let fault = if h <= 0.0 {
                Some(MotorFault::Dead)
            } else if h < 1.0 {
                Some(MotorFault::Weak(h))
            } else {
                None
            };
            damage.faults.extend(fault.map(|f| (motor, f)));
        }
        damage
    }
}

impl fmt::Display for Damage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.faults.is_empty() {
            return write!(f, "none");
        }
        let parts: Vec<String> = self
            .faults()
            .map(|(m, fault)| format!("{m}:{fault}"))
            .collect();
        write!(f, "{}", parts.join(","))
    }
}

impl FromStr for Damage {
    type Err = DamageSpecError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let spec = spec.trim();
        if spec.is_empty() {
            return Err(DamageSpecError::Empty);
        }
        if spec.eq_ignore_ascii_case("none") || spec.eq_ignore_ascii_case("healthy") {
            return Ok(Damage::none());
        }
        let mut damage = Damage::none();
        for item in spec.split(',') {
            let item = item.trim();
            let (index, mode) = match item.split_once(':') {
                Some((index, mode)) => (index.trim(), Some(mode.trim())),
                None => (item, None),
            };
            let motor: usize = index
                .parse()
                .map_err(|_| DamageSpecError::BadIndex(index.to_string()))?;
            let fault = match mode {
                None => MotorFault::Dead,
                Some(mode) => parse_mode(motor, mode)?,
            };
            if damage.faults.contains_key(&motor) {
                return Err(DamageSpecError::Duplicate(motor));
            }
            damage.set(motor, Some(fault))?;
        }
        Ok(damage)
    }
}

fn parse_mode(motor: usize, mode: &str) -> Result<MotorFault, DamageSpecError> {
    let lower = mode.to_ascii_lowercase();
    if lower == "dead" {
        return Ok(MotorFault::Dead);
    }
    if lower == "locked" || lower == "lock" {
        return Ok(MotorFault::Locked);
    }
    if let Some(value) = lower.strip_prefix("weak=") {
        let k: f64 = value
            .trim()
            .parse()
            .map_err(|_| DamageSpecError::BadWeakFactor {
                motor,
                value: value.to_string(),
            })?;
        if !(k > 0.0 && k < 1.0) {
            return Err(DamageSpecError::BadWeakFactor {
                motor,
                value: value.to_string(),
            });
        }
        return Ok(MotorFault::Weak(k));
    }
    Err(DamageSpecError::UnknownMode {
        motor,
        mode: mode.to_string(),
    })
}

impl Serialize for Damage {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for Damage {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let spec = String::deserialize(deserializer)?;
        spec.parse().map_err(serde::de::Error::custom)
    }
}

/// The damage cases of an experiment: what the model is trained on, and the unseen cases it is
/// evaluated on (the paper trains on some single motors and tests on other motors and on pairs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DamageSets {
    /// Damages drawn for the data-collecting robots.
    pub train: Vec<Damage>,
    /// Unseen single-motor damages.
    pub test_single: Vec<Damage>,
    /// Unseen multi-motor damages.
    pub test_pair: Vec<Damage>,
}

/// Why a damage-set file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum DamageSetsError {
    #[error("cannot read damage sets from {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid damage sets in {path}: {message}")]
    Invalid { path: String, message: String },
}

impl DamageSets {
    pub fn load(path: &Path) -> Result<Self, DamageSetsError> {
        let text = std::fs::read_to_string(path).map_err(|source| DamageSetsError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text).map_err(|message| DamageSetsError::Invalid {
            path: path.display().to_string(),
            message,
        })
    }

    /// Parses and checks: no empty set, and no test case that also appears in the training set.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let sets: DamageSets = toml::from_str(text).map_err(|e| e.to_string())?;
        if sets.train.is_empty() {
            return Err("`train` must list at least one damage".into());
        }
        for (name, cases) in [
            ("test_single", &sets.test_single),
            ("test_pair", &sets.test_pair),
        ] {
            if let Some(seen) = cases.iter().find(|case| sets.train.contains(case)) {
                return Err(format!(
                    "`{name}` case `{seen}` is also in `train`: test damages must be unseen"
                ));
            }
        }
        Ok(sets)
    }

    /// Whether every case names only motors of a robot with `motors` motors.
    pub fn check_motors(&self, motors: usize) -> Result<(), String> {
        for (name, cases) in [
            ("train", &self.train),
            ("test_single", &self.test_single),
            ("test_pair", &self.test_pair),
        ] {
            for case in cases {
                case.check_motors(motors)
                    .map_err(|e| format!("`{name}` case `{case}`: {e}"))?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_mode_and_round_trips() {
        let damage: Damage = "3:dead, 5:locked,1:weak=0.5,7".parse().unwrap();
        assert_eq!(damage.fault(3), Some(MotorFault::Dead));
        assert_eq!(damage.fault(5), Some(MotorFault::Locked));
        assert_eq!(damage.fault(1), Some(MotorFault::Weak(0.5)));
        assert_eq!(damage.fault(7), Some(MotorFault::Dead));
        let read =
            Damage::from_health_vector(&Damage::from_str("3,5:weak=0.5").unwrap().health_vector(8));
        assert_eq!(read.to_string(), "3:dead,5:weak=0.5");
        assert!(Damage::from_health_vector(&[1.0; 8]).is_healthy());
        assert_eq!(damage.fault(0), None);
        assert_eq!(
            damage.health_vector(8),
            [1.0, 0.5, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0]
        );
        let again: Damage = damage.to_string().parse().unwrap();
        assert_eq!(again, damage);
        assert_eq!("none".parse::<Damage>().unwrap(), Damage::none());
        assert_eq!(Damage::none().health_vector(12), [1.0; 12]);
        // A damage names motors by number; the robot it is applied to decides which exist.
        let twelfth: Damage = "11".parse().unwrap();
        assert_eq!(twelfth.check_motors(12), Ok(()));
        assert_eq!(
            twelfth.check_motors(8),
            Err(DamageSpecError::UnknownMotor {
                motor: 11,
                motors: 8
            })
        );
        let message = twelfth.check_motors(8).unwrap_err().to_string();
        assert!(message.contains("unknown motor index 11"), "{message}");
        assert_eq!(twelfth.health_vector(8), [1.0; 8]);
    }

    #[test]
    fn rejects_bad_specs_with_the_reason() {
        assert_eq!(
            "x:dead".parse::<Damage>(),
            Err(DamageSpecError::BadIndex("x".into()))
        );
        assert_eq!(
            "-1".parse::<Damage>(),
            Err(DamageSpecError::BadIndex("-1".into()))
        );
        assert!(matches!(
            "2:broken".parse::<Damage>(),
            Err(DamageSpecError::UnknownMode { motor: 2, .. })
        ));
        assert!(matches!(
            "2:weak=1.5".parse::<Damage>(),
            Err(DamageSpecError::BadWeakFactor { motor: 2, .. })
        ));
        assert!(matches!(
            "2:weak=abc".parse::<Damage>(),
            Err(DamageSpecError::BadWeakFactor { .. })
        ));
        assert!(matches!(
            "2:weak=NaN".parse::<Damage>(),
            Err(DamageSpecError::BadWeakFactor { .. })
        ));
        assert_eq!(
            "2,2:locked".parse::<Damage>(),
            Err(DamageSpecError::Duplicate(2))
        );
        assert_eq!("".parse::<Damage>(), Err(DamageSpecError::Empty));
    }

    #[test]
    fn shipped_damage_sets_load_and_keep_test_cases_unseen() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/damage_sets.toml");
        let sets = DamageSets::load(&path).unwrap();
        assert!(
            !sets.train.is_empty() && !sets.test_single.is_empty() && !sets.test_pair.is_empty()
        );
        assert!(sets.test_pair.iter().all(|d| d.faults().count() == 2));

        let overlapping = "train = [\"7\"]\ntest_single = [\"7\"]\ntest_pair = []\n";
        assert!(DamageSets::from_toml(overlapping)
            .unwrap_err()
            .contains("unseen"));
        let unknown_motor = "train = [\"9\"]\ntest_single = []\ntest_pair = []\n";
        let twelve_motors = DamageSets::from_toml(unknown_motor).unwrap();
        assert_eq!(twelve_motors.check_motors(12), Ok(()));
        assert!(twelve_motors
            .check_motors(8)
            .unwrap_err()
            .contains("`train` case `9:dead`: unknown motor index 9"));
        sets.check_motors(crate::test_robots::QUADRUPED_MOTORS)
            .unwrap();
        let unknown_key = "train = [\"1\"]\ntest_single = []\ntest_pair = []\nextra = 1\n";
        assert!(DamageSets::from_toml(unknown_key)
            .unwrap_err()
            .contains("extra"));
    }
}
