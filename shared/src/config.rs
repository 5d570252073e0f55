//! The rover domain's configuration (SPEC section 1-2): every SPEC option is a field here, with
//! the SPEC default, and a raw [`DomainConfig`] is validated once into a [`Domain`].

use serde::{Deserialize, Serialize};

/// How G aggregates one POI's observation values over the states of a trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeAggregation {
    /// The best state counts (eq. 5.5).
    #[default]
    Max,
    /// Only the last state counts.
    Final,
    /// Every state counts.
    Sum,
}

/// How the distances of a POI's required observers are combined.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DistanceAggregation {
    /// `V / mean(distances)`.
    #[default]
    Mean,
    /// `V / sum(distances)`.
    Sum,
}

/// What happens at the edge of the world.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WorldBounds {
    /// Rovers may leave the world (SPEC default).
    #[default]
    None,
    /// Positions are clamped to `[0, width] x [0, height]` after each step; the heading still
    /// follows the commanded step.
    Clamp,
}

/// How POI values are drawn: a number, or a table `{ min, max }`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum PoiValues {
    /// Every POI has this value.
    Fixed(f32),
    /// Uniform integers in `min..=max` (SPEC default `1..=10`).
    UniformInt { min: u32, max: u32 },
}

/// By hand rather than `untagged`, whose one message for any mistake ("data did not match any
/// variant of untagged enum") named neither form; a table's errors name its field (`max`
/// missing, an unknown `step`), as every other table's do.
impl<'de> Deserialize<'de> for PoiValues {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<PoiValues, D::Error> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Range {
            min: u32,
            max: u32,
        }
        struct Values;
        impl<'de> serde::de::Visitor<'de> for Values {
            type Value = PoiValues;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number (every POI's value) or a table `{ min, max }` (uniform integers in min..=max)")
            }
            fn visit_f64<E>(self, v: f64) -> Result<PoiValues, E> {
                Ok(PoiValues::Fixed(v as f32))
            }
            fn visit_i64<E>(self, v: i64) -> Result<PoiValues, E> {
                Ok(PoiValues::Fixed(v as f32))
            }
            fn visit_u64<E>(self, v: u64) -> Result<PoiValues, E> {
                Ok(PoiValues::Fixed(v as f32))
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<PoiValues, A::Error> {
                let Range { min, max } = Range::deserialize(serde::de::value::MapAccessDeserializer::new(map))?;
                Ok(PoiValues::UniformInt { min, max })
            }
        }
        deserializer.deserialize_any(Values)
    }
}

impl Default for PoiValues {
    fn default() -> Self {
        PoiValues::UniformInt { min: 1, max: 10 }
    }
}

/// The parameters of G and its counterfactuals (SPEC section 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardParams {
    /// `req[tau]`: observers of each type a POI needs; `[C]` for homogeneous coupling `C`.
    pub requirements: Vec<u32>,
    /// `r_obs`: a rover observes a POI when strictly closer than this.
    pub observation_radius: f32,
    /// `d_min`: distances are clamped to at least this.
    pub min_distance: f32,
    /// Whether the initial state `t = 0` counts.
    pub include_initial: bool,
    pub time_aggregation: TimeAggregation,
    pub distance_aggregation: DistanceAggregation,
}

impl RewardParams {
    /// The SPEC defaults with homogeneous coupling `coupling`.
    pub fn with_coupling(coupling: u32) -> RewardParams {
        RewardParams::with_requirements(vec![coupling])
    }

    /// The SPEC defaults with heterogeneous requirements.
    pub fn with_requirements(requirements: Vec<u32>) -> RewardParams {
        RewardParams {
            requirements,
            observation_radius: 4.0,
            min_distance: 1.0,
            include_initial: true,
            time_aggregation: TimeAggregation::Max,
            distance_aggregation: DistanceAggregation::Mean,
        }
    }

    /// Number of rover types the requirements speak of.
    pub fn n_types(&self) -> usize {
        self.requirements.len()
    }

    /// `sum(req)`: how many distances one observation averages.
    pub fn total_required(&self) -> u32 {
        self.requirements.iter().sum()
    }

    /// Checks the parameters; `prefix` names where they came from in error messages.
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let field = |name: &str| format!("{prefix}{name}");
        if self.requirements.is_empty() {
            return Err(ConfigError::new(field("requirements"), "must name at least one type"));
        }
        if self.requirements.len() > u8::MAX as usize {
            return Err(ConfigError::new(field("requirements"), "at most 255 rover types"));
        }
        let name = field(if self.requirements.len() == 1 { "coupling" } else { "requirements" });
        // Before the total: 255 types of at most 1024 fit a `u32` sum.
        if self.requirements.iter().any(|&r| r > 1024) {
            return Err(ConfigError::new(name, "at most 1024 observers per type"));
        }
        if self.total_required() == 0 {
            return Err(ConfigError::new(name, "a POI must need at least one observer"));
        }
        check_positive_finite(&field("observation_radius"), self.observation_radius)?;
        check_positive_finite(&field("min_distance"), self.min_distance)?;
        Ok(())
    }
}

/// A domain config as written in TOML. Unknown keys are an error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DomainConfig {
    /// World width `W`.
    pub width: f32,
    /// World height `H`.
    pub height: f32,
    /// Number of POIs `P`.
    pub pois: u32,
    /// POI values: a number (fixed) or `{ min = 1, max = 10 }` (uniform integers).
    pub poi_value: PoiValues,
    /// Minimum distance between any two POIs (rejection sampling).
    pub min_poi_separation: f32,
    /// Team composition: rovers of each type, e.g. `[12]` or `[3, 3, 3]`. Rovers are numbered
    /// type by type.
    pub rovers: Vec<u32>,
    /// Side of the central square rovers start in.
    pub start_box: f32,
    /// Steps `T`; a trajectory has `T + 1` states.
    pub steps: u32,
    /// Hidden units `H` of each policy.
    pub hidden: u32,
    /// Homogeneous coupling `C`; exclusive with `requirements`.
    pub coupling: Option<u32>,
    /// Heterogeneous requirements `req[tau]`, one per type; exclusive with `coupling`.
    pub requirements: Option<Vec<u32>>,
    pub observation_radius: f32,
    pub min_distance: f32,
    /// `d_max`: a step is at most `d_max` along each body axis.
    pub max_step: f32,
    pub include_initial: bool,
    pub time_aggregation: TimeAggregation,
    pub distance_aggregation: DistanceAggregation,
    pub bounds: WorldBounds,
}

impl Default for DomainConfig {
    fn default() -> Self {
        DomainConfig {
            width: 30.0,
            height: 30.0,
            pois: 10,
            poi_value: PoiValues::default(),
            min_poi_separation: 0.0,
            rovers: vec![12],
            start_box: 3.0,
            steps: 20,
            hidden: 9,
            coupling: None,
            requirements: None,
            observation_radius: 4.0,
            min_distance: 1.0,
            max_step: 1.0,
            include_initial: true,
            time_aggregation: TimeAggregation::Max,
            distance_aggregation: DistanceAggregation::Mean,
            bounds: WorldBounds::None,
        }
    }
}

/// A validated domain: what the evaluator runs.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Domain {
    pub width: f32,
    pub height: f32,
    pub n_pois: usize,
    pub poi_value: PoiValues,
    pub min_poi_separation: f32,
    /// Rovers of each type.
    pub rovers_per_type: Vec<u32>,
    /// Type of every rover, in rover order.
    pub rover_types: Vec<u8>,
    pub start_box: f32,
    pub steps: usize,
    pub hidden: usize,
    pub max_step: f32,
    pub bounds: WorldBounds,
    pub reward: RewardParams,
}

impl Domain {
    /// Team size `N`.
    pub fn n_rovers(&self) -> usize {
        self.rover_types.len()
    }

    /// Weights of one policy: `11 H + 2` (SPEC section 1).
    pub fn n_weights(&self) -> usize {
        policy_weights(self.hidden)
    }

    /// States of a trajectory: `T + 1`.
    pub fn n_states(&self) -> usize {
        self.steps + 1
    }

    /// The config this domain was validated from (round-trips through [`DomainConfig::validate`]).
    pub fn to_config(&self) -> DomainConfig {
        let homogeneous = self.rovers_per_type.len() == 1;
        DomainConfig {
            width: self.width,
            height: self.height,
            pois: self.n_pois as u32,
            poi_value: self.poi_value,
            min_poi_separation: self.min_poi_separation,
            rovers: self.rovers_per_type.clone(),
            start_box: self.start_box,
            steps: self.steps as u32,
            hidden: self.hidden as u32,
            coupling: homogeneous.then(|| self.reward.requirements[0]),
            requirements: (!homogeneous).then(|| self.reward.requirements.clone()),
            observation_radius: self.reward.observation_radius,
            min_distance: self.reward.min_distance,
            max_step: self.max_step,
            include_initial: self.reward.include_initial,
            time_aggregation: self.reward.time_aggregation,
            distance_aggregation: self.reward.distance_aggregation,
            bounds: self.bounds,
        }
    }

    /// This domain as TOML, e.g. to send it to another process.
    pub fn to_toml(&self) -> String {
        toml::to_string(&self.to_config()).expect("a domain config always encodes")
    }

    /// Parses and validates a TOML domain table.
    pub fn from_toml(text: &str) -> Result<Domain, ConfigError> {
        let raw: DomainConfig =
            toml::from_str(text).map_err(|e| ConfigError::new("domain", e.message().to_string()))?;
        raw.validate()
    }
}

/// Weights of a `8-H-2` policy.
pub fn policy_weights(hidden: usize) -> usize {
    11 * hidden + 2
}

impl DomainConfig {
    /// Checks every field and resolves the config; errors name the field.
    pub fn validate(&self) -> Result<Domain, ConfigError> {
        check_positive_finite("width", self.width)?;
        check_positive_finite("height", self.height)?;
        check_positive_finite("start_box", self.start_box)?;
        check_positive_finite("max_step", self.max_step)?;
        if !(self.min_poi_separation.is_finite() && self.min_poi_separation >= 0.0) {
            return Err(ConfigError::new("min_poi_separation", "must be a finite number >= 0"));
        }
        if self.start_box > self.width.min(self.height) {
            return Err(ConfigError::new("start_box", "must fit inside the world"));
        }
        if self.rovers.is_empty() || self.rovers.len() > u8::MAX as usize {
            return Err(ConfigError::new("rovers", "must list 1 to 255 types"));
        }
        // In `u64`: 255 counts of up to `u32::MAX` overflow a `u32` sum.
        let n_rovers: u64 = self.rovers.iter().map(|&r| u64::from(r)).sum();
        if n_rovers == 0 || n_rovers > 1 << 16 {
            return Err(ConfigError::new("rovers", "the team must have 1 to 65536 rovers"));
        }
        if self.pois == 0 || self.pois > 1 << 16 {
            return Err(ConfigError::new("pois", "must be between 1 and 65536"));
        }
        match self.poi_value {
            PoiValues::Fixed(v) => check_positive_finite("poi_value", v)?,
            PoiValues::UniformInt { min, max } => {
                if min == 0 || min > max {
                    return Err(ConfigError::new("poi_value", "needs 1 <= min <= max"));
                }
            }
        }
        if self.min_poi_separation > 0.0 {
            // A crude packing bound keeps rejection sampling from running forever.
            let area_per_poi = std::f32::consts::PI * (self.min_poi_separation / 2.0).powi(2);
            if area_per_poi * self.pois as f32 > 0.5 * self.width * self.height {
                return Err(ConfigError::new("min_poi_separation", "too large for that many POIs in this world"));
            }
        }
        if self.steps == 0 || self.steps > 100_000 {
            return Err(ConfigError::new("steps", "must be between 1 and 100000"));
        }
        if self.hidden == 0 || self.hidden > 4096 {
            return Err(ConfigError::new("hidden", "must be between 1 and 4096"));
        }
        let requirements = match (&self.coupling, &self.requirements) {
            (Some(_), Some(_)) => {
                return Err(ConfigError::new("coupling", "give `coupling` or `requirements`, not both"));
            }
            (None, None) => {
                return Err(ConfigError::new("coupling", "missing: give `coupling` or `requirements`"));
            }
            (Some(0), None) => return Err(ConfigError::new("coupling", "must be at least 1")),
            (Some(c), None) => {
                if self.rovers.len() != 1 {
                    return Err(ConfigError::new(
                        "coupling",
                        "homogeneous coupling needs one rover type; use `requirements` for several",
                    ));
                }
                vec![*c]
            }
            (None, Some(req)) => {
                if req.len() != self.rovers.len() {
                    return Err(ConfigError::new(
                        "requirements",
                        format!("has {} entries but `rovers` has {} types", req.len(), self.rovers.len()),
                    ));
                }
                req.clone()
            }
        };
        let reward = RewardParams {
            requirements,
            observation_radius: self.observation_radius,
            min_distance: self.min_distance,
            include_initial: self.include_initial,
            time_aggregation: self.time_aggregation,
            distance_aggregation: self.distance_aggregation,
        };
        reward.validate("")?;
        for (tau, (&need, &have)) in reward.requirements.iter().zip(&self.rovers).enumerate() {
            if need > have {
                let name = if self.coupling.is_some() { "coupling" } else { "requirements" };
                return Err(ConfigError::new(
                    name,
                    format!("type {tau} needs {need} observers but the team has only {have} rovers of it"),
                ));
            }
        }
        let rover_types = self
            .rovers
            .iter()
            .enumerate()
            .flat_map(|(tau, &count)| std::iter::repeat_n(tau as u8, count as usize))
            .collect();
        Ok(Domain {
            width: self.width,
            height: self.height,
            n_pois: self.pois as usize,
            poi_value: self.poi_value,
            min_poi_separation: self.min_poi_separation,
            rovers_per_type: self.rovers.clone(),
            rover_types,
            start_box: self.start_box,
            steps: self.steps as usize,
            hidden: self.hidden as usize,
            max_step: self.max_step,
            bounds: self.bounds,
            reward,
        })
    }
}

fn check_positive_finite(field: &str, value: f32) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(field, format!("must be a finite number > 0, got {value}")))
    }
}

/// A config field that is missing, malformed or inconsistent.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct ConfigError {
    /// The field, as written in the config (dotted for nested tables).
    pub field: String,
    pub message: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> ConfigError {
        ConfigError { field: field.into(), message: message.into() }
    }

    /// The same error with `prefix` put before the field name (e.g. `domain.`).
    pub fn within(mut self, prefix: &str) -> ConfigError {
        self.field = format!("{prefix}{}", self.field);
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Domain, ConfigError> {
        Domain::from_toml(text)
    }

    #[test]
    fn defaults_are_the_spec_defaults() {
        let d = parse("coupling = 3").unwrap();
        assert_eq!(d.n_rovers(), 12);
        assert_eq!(d.n_pois, 10);
        assert_eq!(d.n_weights(), 101);
        assert_eq!(d.n_states(), 21);
        assert_eq!(d.reward, RewardParams::with_coupling(3));
        assert_eq!(d.width, 30.0);
    }

    #[test]
    fn heterogeneous_types_are_numbered_type_by_type() {
        let d = parse("rovers = [2, 1, 2]\nrequirements = [1, 1, 2]").unwrap();
        assert_eq!(d.rover_types, vec![0, 0, 1, 2, 2]);
    }

    #[test]
    fn bad_fields_are_named() {
        let cases = [
            ("coupling = 0", "coupling"),
            ("", "coupling"),
            ("coupling = 3\nrequirements = [3]", "coupling"),
            ("coupling = 13", "coupling"),
            ("coupling = 3\nobservation_radius = -1.0", "observation_radius"),
            ("coupling = 3\nsteps = 0", "steps"),
            ("rovers = [3, 3]\nrequirements = [1]", "requirements"),
            ("rovers = [3, 3]\nrequirements = [1, 4]", "requirements"),
            ("coupling = 3\npoi_value = { min = 5, max = 2 }", "poi_value"),
            // Counts whose `u32` sum overflows (to 1, or to 0): named, not a panic in a debug
            // build, nor, in a release one, a sum that wraps into range (4 GiB of rover types).
            ("rovers = [4294967295, 2]\nrequirements = [1, 1]", "rovers"),
            ("rovers = [4294967295, 1]\nrequirements = [1, 1]", "rovers"),
            ("rovers = [3, 3]\nrequirements = [4294967295, 1]", "requirements"),
            ("rovers = [3, 3]\nrequirements = [4294967295, 2]", "requirements"),
            ("coupling = 4294967295", "coupling"),
            // Both out of range (as `bench --rovers 100000` scales the POIs): the rovers named.
            ("rovers = [100000]\npois = 83333\ncoupling = 3", "rovers"),
        ];
        for (text, field) in cases {
            let err = parse(text).unwrap_err();
            assert_eq!(err.field, field, "{text:?}: {err}");
        }
        let err = parse("coupling = 3\ncuopling = 2").unwrap_err();
        assert!(err.message.contains("cuopling"), "{err}");
    }

    #[test]
    fn domains_round_trip_through_toml() {
        for text in
            ["coupling = 3", "rovers = [2, 1, 2]\nrequirements = [1, 0, 2]\npoi_value = 2.5\nbounds = \"clamp\""]
        {
            let d = parse(text).unwrap();
            assert_eq!(Domain::from_toml(&d.to_toml()).unwrap(), d);
        }
    }

    #[test]
    fn fixed_poi_value_parses() {
        let d = parse("coupling = 1\npoi_value = 2.5").unwrap();
        assert_eq!(d.poi_value, PoiValues::Fixed(2.5));
        assert_eq!(parse("coupling = 1\npoi_value = 3").unwrap().poi_value, PoiValues::Fixed(3.0));
        let range = parse("coupling = 1\npoi_value = { min = 2, max = 7 }").unwrap();
        assert_eq!(range.poi_value, PoiValues::UniformInt { min: 2, max: 7 });
    }

    /// A malformed `poi_value` says what it expects, or which field of the table is wrong;
    /// a table's unknown field is refused, not ignored.
    #[test]
    fn malformed_poi_values_say_what_is_wrong() {
        let cases = [
            ("poi_value = [1.0, 2.0]", "a number (every POI's value) or a table `{ min, max }`"),
            ("poi_value = \"high\"", "a number (every POI's value) or a table `{ min, max }`"),
            ("poi_value = { min = 1 }", "missing field `max`"),
            ("poi_value = { min = 1, max = 3, step = 1 }", "unknown field `step`"),
            ("poi_value = { min = 1.5, max = 3 }", "invalid type: floating point `1.5`, expected u32"),
        ];
        for (text, expected) in cases {
            let err = parse(&format!("coupling = 2\n{text}")).unwrap_err();
            assert!(err.message.contains(expected), "{text:?}: {err}");
        }
    }
}
