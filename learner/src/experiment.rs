//! Experiments as data: a TOML file (or a shipped preset) checked once into an
//! [`Experiment`] before any work starts.

use serde::{Deserialize, Serialize};
use stepstone_shared::{ConfigError, Domain, DomainConfig, RewardKind};

use crate::ccea::{CceaParams, FailurePlan};
use crate::stateless::StatelessParams;

/// The presets: one per row of SPEC section 7.
pub const PRESETS: &[(&str, &str)] = &[
    ("fig4.2", include_str!("../presets/fig4.2.toml")),
    ("fig4.3", include_str!("../presets/fig4.3.toml")),
    ("fig4.4", include_str!("../presets/fig4.4.toml")),
    ("fig4.5", include_str!("../presets/fig4.5.toml")),
    ("fig5.3", include_str!("../presets/fig5.3.toml")),
    ("fig5.4", include_str!("../presets/fig5.4.toml")),
    ("fig5.5", include_str!("../presets/fig5.5.toml")),
    ("fig5.6", include_str!("../presets/fig5.6.toml")),
    ("fig5.7", include_str!("../presets/fig5.7.toml")),
    ("fig5.8", include_str!("../presets/fig5.8.toml")),
    ("fig5.9", include_str!("../presets/fig5.9.toml")),
    ("fig5.10", include_str!("../presets/fig5.10.toml")),
];

/// An experiment file as written. Unknown keys are an error.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    #[serde(default = "default_trials")]
    pub trials: u32,
    #[serde(default)]
    pub seed: u64,
    /// Rewards to compare: any of `G`, `D`, `Dpp`.
    pub rewards: Vec<String>,
    /// Record every n-th generation or episode (the last one always); default: at most about
    /// 300 points per trial.
    pub record_every: Option<u32>,
    /// Record and plot the champion team's paths (fig5.4, fig5.8).
    #[serde(default)]
    pub paths: bool,
    pub rover: Option<RoverSection>,
    pub stateless: Option<StatelessParams>,
    pub sweep: Option<SweepSection>,
}

fn default_trials() -> u32 {
    50
}

/// The continuous rover domain and its coevolutionary learner.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RoverSection {
    #[serde(default)]
    pub learner: CceaParams,
    pub domain: DomainConfig,
    pub failures: Option<FailurePlan>,
}

/// A parameter swept over values; each value is a variant of the experiment.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSection {
    pub coupling: Vec<u32>,
}

/// A checked experiment.
#[derive(Clone, Debug, Serialize)]
pub struct Experiment {
    pub name: String,
    pub description: String,
    pub trials: u32,
    pub seed: u64,
    pub rewards: Vec<RewardKind>,
    pub record_every: u32,
    pub paths: bool,
    /// One entry per sweep value (a single one without a sweep).
    pub variants: Vec<Variant>,
    /// The name of the swept parameter, if any (`coupling`).
    pub swept: Option<String>,
    /// The file as resolved, for `config.toml`.
    #[serde(skip)]
    pub file: ExperimentFile,
}

/// One setting of the experiment.
#[derive(Clone, Debug, Serialize)]
pub struct Variant {
    /// The swept parameter's value.
    pub value: Option<u32>,
    pub setting: Setting,
}

#[derive(Clone, Debug, Serialize)]
pub enum Setting {
    Rover { learner: CceaParams, domain: Domain, failures: Option<FailurePlan> },
    Stateless(StatelessParams),
}

impl Setting {
    /// Generations or episodes.
    pub fn length(&self) -> u32 {
        match self {
            Setting::Rover { learner, .. } => learner.generations,
            Setting::Stateless(p) => p.episodes,
        }
    }

    /// `generation` or `episode`, the column name of the curves.
    pub fn step_name(&self) -> &'static str {
        match self {
            Setting::Rover { .. } => "generation",
            Setting::Stateless(_) => "episode",
        }
    }
}

/// Overrides from the command line.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    pub trials: Option<u32>,
    pub generations: Option<u32>,
    pub seed: Option<u64>,
}

impl Experiment {
    /// The rover domains of its settings (none in the stateless domain).
    pub fn rover_domains(&self) -> impl Iterator<Item = &Domain> {
        self.variants.iter().filter_map(|v| match &v.setting {
            Setting::Rover { domain, .. } => Some(domain),
            Setting::Stateless(_) => None,
        })
    }

    /// Whether it is of the stateless domain (no rollouts: its trials run on the learner's
    /// threads, with no evaluation session).
    pub fn stateless(&self) -> bool {
        self.rover_domains().next().is_none()
    }

    /// A preset by name, or a TOML file by path.
    pub fn load(spec: &str, overrides: &Overrides) -> Result<Experiment, ConfigError> {
        let text = match PRESETS.iter().find(|(name, _)| *name == spec) {
            Some((_, text)) => text.to_string(),
            None => {
                let path = std::path::Path::new(spec);
                if !path.exists() {
                    let names: Vec<&str> = PRESETS.iter().map(|p| p.0).collect();
                    return Err(ConfigError::new(
                        "experiment",
                        format!("`{spec}` is neither a preset ({}) nor a file", names.join(", ")),
                    ));
                }
                std::fs::read_to_string(path).map_err(|e| ConfigError::new(spec, format!("cannot read: {e}")))?
            }
        };
        Experiment::parse(&text, overrides)
    }

    /// Parses and checks an experiment TOML.
    pub fn parse(text: &str, overrides: &Overrides) -> Result<Experiment, ConfigError> {
        let mut file: ExperimentFile = toml::from_str(text).map_err(|e| {
            let at = e.span().map(|s| line_of(text, s.start)).map_or(String::new(), |l| format!(" (line {l})"));
            ConfigError::new("experiment", format!("{}{at}", e.message()))
        })?;
        if let Some(t) = overrides.trials {
            file.trials = t;
        }
        if let Some(s) = overrides.seed {
            file.seed = s;
        }
        if let Some(g) = overrides.generations {
            if let Some(r) = &mut file.rover {
                r.learner.generations = g;
            }
            if let Some(s) = &mut file.stateless {
                s.episodes = g;
            }
        }
        file.validate()
    }
}

fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].matches('\n').count() + 1
}

/// Trials one run holds at most: each keeps its curve in memory until the run writes them.
pub const MAX_RUN_TRIALS: u64 = 1_000_000;

/// Curve points one run holds at most: 40 bytes each in memory, about 30 in `curves.csv`.
pub const MAX_RUN_POINTS: u64 = 50_000_000;

impl ExperimentFile {
    fn validate(&self) -> Result<Experiment, ConfigError> {
        if self.name.trim().is_empty() || self.name.contains(['/', '\\']) {
            return Err(ConfigError::new("name", "must be a non-empty name without slashes"));
        }
        if self.trials == 0 {
            return Err(ConfigError::new("trials", "must be at least 1"));
        }
        if self.rewards.is_empty() {
            return Err(ConfigError::new("rewards", "name at least one of G, D, Dpp"));
        }
        repeated("rewards", &self.rewards)?;
        let mut rewards = Vec::new();
        for name in &self.rewards {
            let kind = RewardKind::from_name(name)
                .ok_or_else(|| ConfigError::new("rewards", format!("unknown reward `{name}` (G, D, Dpp)")))?;
            rewards.push(kind);
        }
        let values: Vec<Option<u32>> = match &self.sweep {
            None => vec![None],
            Some(s) if s.coupling.is_empty() => {
                return Err(ConfigError::new("sweep.coupling", "needs at least one value"));
            }
            // A value twice would run its trials twice and report them as two settings.
            Some(s) => {
                repeated("sweep.coupling", &s.coupling)?;
                s.coupling.iter().map(|&c| Some(c)).collect()
            }
        };
        let mut variants = Vec::new();
        for value in values {
            let setting = match (&self.rover, &self.stateless) {
                (Some(_), Some(_)) | (None, None) => {
                    return Err(ConfigError::new("rover", "give exactly one of [rover] or [stateless]"));
                }
                (Some(rover), None) => {
                    let mut domain = rover.domain.clone();
                    if let Some(c) = value {
                        if domain.requirements.is_some() {
                            return Err(ConfigError::new("sweep.coupling", "needs a homogeneous domain (`coupling`)"));
                        }
                        domain.coupling = Some(c);
                    }
                    let domain = domain.validate().map_err(|e| e.within("rover.domain."))?;
                    check_learner(&rover.learner)?;
                    if let Some(f) = &rover.failures {
                        if !(0.0..=1.0).contains(&f.fraction) {
                            return Err(ConfigError::new("rover.failures.fraction", "must be within [0, 1]"));
                        }
                        if f.generation >= rover.learner.generations {
                            return Err(ConfigError::new(
                                "rover.failures.generation",
                                format!("must be below rover.learner.generations ({})", rover.learner.generations),
                            ));
                        }
                    }
                    Setting::Rover { learner: rover.learner.clone(), domain, failures: rover.failures.clone() }
                }
                (None, Some(stateless)) => {
                    let mut p = stateless.clone();
                    if let Some(c) = value {
                        p.coupling = c;
                    }
                    check_stateless(&p)?;
                    Setting::Stateless(p)
                }
            };
            variants.push(Variant { value, setting });
        }
        if self.paths && self.rover.is_none() {
            return Err(ConfigError::new("paths", "only the rover domain has paths"));
        }
        let length = variants[0].setting.length();
        let record_every = match self.record_every {
            Some(0) => return Err(ConfigError::new("record_every", "must be at least 1")),
            Some(n) => n,
            None => length.div_ceil(300).max(1),
        };
        // A run holds every trial's curve until it writes them.
        let trials = u64::from(self.trials) * rewards.len() as u64 * variants.len() as u64;
        if trials > MAX_RUN_TRIALS {
            return Err(ConfigError::new(
                "trials",
                format!(
                    "{} trials x {} rewards x {} settings is {trials} trials in one run; at most {MAX_RUN_TRIALS} (a sweep runs more: as many seeds as it lists, each a run)",
                    self.trials,
                    rewards.len(),
                    variants.len()
                ),
            ));
        }
        let points = trials * (u64::from(length.div_ceil(record_every)) + 1);
        if points > MAX_RUN_POINTS {
            return Err(ConfigError::new(
                "record_every",
                format!(
                    "{trials} trials of {length} steps, recorded every {record_every}, make {points} curve points; at most {MAX_RUN_POINTS} (record less often, or fewer trials)"
                ),
            ));
        }
        Ok(Experiment {
            name: self.name.clone(),
            description: self.description.clone(),
            trials: self.trials,
            seed: self.seed,
            rewards,
            record_every,
            paths: self.paths,
            swept: self.sweep.as_ref().map(|_| "coupling".to_string()),
            variants,
            file: self.clone(),
        })
    }
}

fn check_learner(p: &CceaParams) -> Result<(), ConfigError> {
    if p.generations == 0 {
        return Err(ConfigError::new("rover.learner.generations", "must be at least 1"));
    }
    if p.pool_size == 0 || p.pool_size > 1 << 16 {
        return Err(ConfigError::new("rover.learner.pool_size", "must be between 1 and 65536"));
    }
    for (name, v) in [("mutation_rate", p.mutation_rate), ("epsilon", p.epsilon)] {
        if !(0.0..=1.0).contains(&v) {
            return Err(ConfigError::new(format!("rover.learner.{name}"), "must be within [0, 1]"));
        }
    }
    if !(p.mutation_sigma.is_finite() && p.mutation_sigma >= 0.0) {
        return Err(ConfigError::new("rover.learner.mutation_sigma", "must be a finite number >= 0"));
    }
    Ok(())
}

/// Action values one stateless trial holds at most (8 bytes each).
pub const MAX_STATELESS_VALUES: u64 = 100_000_000;
/// Steps of the stateless optimum's dynamic programming one trial may take (about a second
/// each billion, here).
pub const MAX_OPTIMUM_STEPS: u64 = 4_000_000_000;

fn check_stateless(p: &StatelessParams) -> Result<(), ConfigError> {
    let bad = |f: &str, m: &str| Err(ConfigError::new(format!("stateless.{f}"), m));
    if p.agents == 0 || p.agents > 100_000 {
        return bad("agents", "must be between 1 and 100000");
    }
    if p.pois == 0 || p.pois > 100_000 {
        return bad("pois", "must be between 1 and 100000");
    }
    if p.coupling == 0 {
        return bad("coupling", "must be at least 1");
    }
    if p.coupling > p.agents {
        return bad("coupling", "needs more agents than there are");
    }
    if p.episodes == 0 {
        return bad("episodes", "must be at least 1");
    }
    // Each trial holds `agents x pois` action values and computes the optimum first.
    let cells = u64::from(p.agents) * u64::from(p.pois);
    if cells > MAX_STATELESS_VALUES {
        return Err(ConfigError::new(
            "stateless.pois",
            format!(
                "{} agents x {} POIs is {cells} action values per trial; at most {MAX_STATELESS_VALUES}",
                p.agents, p.pois
            ),
        ));
    }
    let steps = p.optimum_steps();
    if steps > MAX_OPTIMUM_STEPS {
        return Err(ConfigError::new(
            "stateless.agents",
            format!(
                "the best G of {} agents on {} POIs with coupling {} takes {steps} steps to find; at most {MAX_OPTIMUM_STEPS} (fewer agents, POIs or a lower coupling)",
                p.agents, p.pois, p.coupling
            ),
        ));
    }
    if !(p.value.is_finite() && p.value > 0.0) {
        return bad("value", "must be a finite number > 0");
    }
    if !(0.0..=1.0).contains(&p.epsilon) {
        return bad("epsilon", "must be within [0, 1]");
    }
    if !(p.alpha > 0.0 && p.alpha <= 1.0) {
        return bad("alpha", "must be within (0, 1]");
    }
    Ok(())
}

/// An error naming `field` if a value of `values` is listed twice (a reward, a swept coupling,
/// a sweep's seed or grid value).
pub(crate) fn repeated<T: PartialEq + std::fmt::Display>(field: &str, values: &[T]) -> Result<(), ConfigError> {
    for (i, value) in values.iter().enumerate() {
        if values[..i].contains(value) {
            return Err(ConfigError::new(field, format!("`{value}` is listed twice")));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_loads_with_the_thesis_defaults() {
        for (name, _) in PRESETS {
            let e = Experiment::load(name, &Overrides::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(e.trials, 50, "{name}");
            assert_eq!(&e.name, name);
            let length = e.variants[0].setting.length();
            assert_eq!(length, if *name == "fig5.10" { 4000 } else { 3000 }, "{name}");
        }
        let e = Experiment::load("fig4.3", &Overrides::default()).unwrap();
        assert_eq!(e.variants.len(), 9);
    }

    #[test]
    fn bad_experiments_name_the_field() {
        let rover = "name = \"x\"\nrewards = [\"G\"]\n[rover.domain]\n";
        let cases = [
            (format!("{rover}coupling = 3\nrovers = [2]"), "rover.domain.coupling"),
            (format!("{rover}rovers = [3, 1]\nrequirements = [1, 2]"), "rover.domain.requirements"),
            (format!("{rover}coupling = 3\nobservation_radius = -1.0"), "rover.domain.observation_radius"),
            (format!("{rover}coupling = 3\n[rover.learner]\ngenerations = 0"), "rover.learner.generations"),
            ("name = \"x\"\nrewards = [\"E\"]\n[rover.domain]\ncoupling = 3".to_string(), "rewards"),
            ("name = \"x\"\nrewards = [\"G\"]\n[stateless]\ncoupling = 0".to_string(), "stateless.coupling"),
            ("name = \"x\"\nrewards = [\"G\"]".to_string(), "rover"),
            ("name = \"x\"\nrewards = [\"G\"]\ntrials = 0\n[stateless]".to_string(), "trials"),
            // Too much to hold: 3 x 400,000 trials; 1,000 trials of 10^6 episodes, every one recorded.
            ("name = \"x\"\nrewards = [\"G\", \"D\", \"Dpp\"]\ntrials = 400000\n[stateless]".to_string(), "trials"),
            (
                "name = \"x\"\nrewards = [\"G\"]\ntrials = 1000\nrecord_every = 1\n[stateless]\nepisodes = 1000000"
                    .to_string(),
                "record_every",
            ),
            // Too much for one trial: 10^10 action values (their count overflowed a `u32`
            // before it was checked); an optimum of 4,000 agents on 1,000 POIs needing 1,000.
            (
                "name = \"x\"\nrewards = [\"G\"]\n[stateless]\nagents = 100000\npois = 100000".to_string(),
                "stateless.pois",
            ),
            (
                "name = \"x\"\nrewards = [\"G\"]\n[stateless]\nagents = 4000\npois = 1000\ncoupling = 1000".to_string(),
                "stateless.agents",
            ),
        ];
        for (text, field) in cases {
            let err = Experiment::parse(&text, &Overrides::default()).unwrap_err();
            assert_eq!(err.field, field, "{text}: {err}");
        }
        let err = Experiment::parse("name = \"x\"\nrewards = [\"G\"]\ntrails = 3\n[stateless]", &Overrides::default())
            .unwrap_err();
        assert!(err.message.contains("trails") && err.message.contains("line 3"), "{err}");
        let err = Experiment::load("fig9.9", &Overrides::default()).unwrap_err();
        assert!(err.message.contains("fig5.3"), "{err}");
    }

    #[test]
    fn overrides_apply() {
        let o = Overrides { trials: Some(2), generations: Some(7), seed: Some(9) };
        let e = Experiment::load("fig5.3", &o).unwrap();
        assert_eq!((e.trials, e.seed, e.variants[0].setting.length(), e.record_every), (2, 9, 7, 1));
    }
}
