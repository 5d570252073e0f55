//! The JSON case of `stepstone score`: how other simulators hand us a recorded trajectory.

use serde::Deserialize;

use crate::config::{ConfigError, DistanceAggregation, RewardParams, TimeAggregation};

/// One case as written in JSON. Unknown keys are an error.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoreCase {
    /// `[x, y, value]` per POI.
    pub pois: Vec<Vec<f64>>,
    /// `trajectory[t][j] = [x, y]`, one state per `t = 0..=T`.
    pub trajectory: Vec<Vec<Vec<f64>>>,
    pub coupling: Option<u32>,
    pub requirements: Option<Vec<u32>>,
    pub rover_types: Option<Vec<i64>>,
    pub observation_radius: Option<f64>,
    pub min_distance: Option<f64>,
    pub include_initial: Option<bool>,
    pub time_aggregation: Option<TimeAggregation>,
    pub distance_aggregation: Option<DistanceAggregation>,
}

/// A checked case, in the simulation's `f32`.
#[derive(Clone, Debug, PartialEq)]
pub struct ValidCase {
    pub poi_x: Vec<f32>,
    pub poi_y: Vec<f32>,
    pub poi_value: Vec<f32>,
    /// `states[t][j] = [x, y]`.
    pub states: Vec<Vec<[f32; 2]>>,
    pub rover_types: Vec<u8>,
    pub params: RewardParams,
}

impl ScoreCase {
    /// Checks every field; errors name the field (with its index where it has one).
    pub fn validate(&self) -> Result<ValidCase, ConfigError> {
        let finite32 = |field: String, v: f64| -> Result<f32, ConfigError> {
            if v.is_finite() && (v as f32).is_finite() {
                Ok(v as f32)
            } else {
                Err(ConfigError::new(field, format!("{v} is not a finite number")))
            }
        };
        if self.pois.is_empty() {
            return Err(ConfigError::new("pois", "needs at least one POI"));
        }
        let (mut poi_x, mut poi_y, mut poi_value) = (Vec::new(), Vec::new(), Vec::new());
        for (p, poi) in self.pois.iter().enumerate() {
            let &[x, y, v] = poi.as_slice() else {
                return Err(ConfigError::new(
                    format!("pois[{p}]"),
                    format!("expected [x, y, value], got {} numbers", poi.len()),
                ));
            };
            let (x, y, v) = (&x, &y, &v);
            poi_x.push(finite32(format!("pois[{p}]"), *x)?);
            poi_y.push(finite32(format!("pois[{p}]"), *y)?);
            let value = finite32(format!("pois[{p}]"), *v)?;
            if value < 0.0 {
                return Err(ConfigError::new(format!("pois[{p}]"), "a POI value must be >= 0"));
            }
            poi_value.push(value);
        }
        let n_rovers = match self.trajectory.first() {
            None => return Err(ConfigError::new("trajectory", "needs at least one state")),
            Some(first) if first.is_empty() => {
                return Err(ConfigError::new("trajectory[0]", "needs at least one rover"));
            }
            Some(first) => first.len(),
        };
        let mut states = Vec::with_capacity(self.trajectory.len());
        for (t, state) in self.trajectory.iter().enumerate() {
            if state.len() != n_rovers {
                return Err(ConfigError::new(
                    format!("trajectory[{t}]"),
                    format!("has {} rovers but trajectory[0] has {n_rovers} (ragged trajectory)", state.len()),
                ));
            }
            let mut row = Vec::with_capacity(n_rovers);
            for (j, position) in state.iter().enumerate() {
                let field = format!("trajectory[{t}][{j}]");
                let &[x, y] = position.as_slice() else {
                    return Err(ConfigError::new(field, format!("expected [x, y], got {} numbers", position.len())));
                };
                let (x, y) = (&x, &y);
                row.push([finite32(field.clone(), *x)?, finite32(field, *y)?]);
            }
            states.push(row);
        }
        let (requirements, rover_types) = match (&self.coupling, &self.requirements) {
            (Some(_), Some(_)) => {
                return Err(ConfigError::new("coupling", "give `coupling` or `requirements`, not both"));
            }
            (None, None) => return Err(ConfigError::new("coupling", "missing: give `coupling` or `requirements`")),
            (Some(0), None) => return Err(ConfigError::new("coupling", "must be at least 1")),
            (Some(c), None) => {
                if self.rover_types.is_some() {
                    return Err(ConfigError::new("rover_types", "only goes with `requirements`"));
                }
                (vec![*c], vec![0u8; n_rovers])
            }
            (None, Some(req)) => {
                let Some(types) = &self.rover_types else {
                    return Err(ConfigError::new("rover_types", "missing: `requirements` needs `rover_types`"));
                };
                if types.len() != n_rovers {
                    return Err(ConfigError::new(
                        "rover_types",
                        format!("has {} entries but the trajectory has {n_rovers} rovers", types.len()),
                    ));
                }
                if req.is_empty() {
                    return Err(ConfigError::new("requirements", "must name at least one type"));
                }
                let mut out = Vec::with_capacity(n_rovers);
                for (j, &ty) in types.iter().enumerate() {
                    if ty < 0 || ty as usize >= req.len() {
                        return Err(ConfigError::new(
                            format!("rover_types[{j}]"),
                            format!("type {ty} is outside the requirements (types 0..{})", req.len()),
                        ));
                    }
                    out.push(ty as u8);
                }
                (req.clone(), out)
            }
        };
        let params = RewardParams {
            requirements,
            observation_radius: finite32("observation_radius".into(), self.observation_radius.unwrap_or(4.0))?,
            min_distance: finite32("min_distance".into(), self.min_distance.unwrap_or(1.0))?,
            include_initial: self.include_initial.unwrap_or(true),
            time_aggregation: self.time_aggregation.unwrap_or_default(),
            distance_aggregation: self.distance_aggregation.unwrap_or_default(),
        };
        params.validate("")?;
        Ok(ValidCase { poi_x, poi_y, poi_value, states, rover_types, params })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two POIs, two states of two rovers, coupling 2: valid.
    fn case() -> ScoreCase {
        ScoreCase {
            pois: vec![vec![1.0, 2.0, 3.0], vec![-4.0, 0.5, 0.0]],
            trajectory: vec![vec![vec![0.0, 0.0], vec![1.5, -2.0]], vec![vec![0.25, 1.0], vec![3.0, 4.0]]],
            coupling: Some(2),
            requirements: None,
            rover_types: None,
            observation_radius: None,
            min_distance: None,
            include_initial: None,
            time_aggregation: None,
            distance_aggregation: None,
        }
    }

    /// The error of `change` applied to the valid case: its field, and that its message
    /// has `words`.
    fn error_of(change: impl FnOnce(&mut ScoreCase), words: &str) -> String {
        let mut c = case();
        change(&mut c);
        let e = c.validate().expect_err("the changed case is invalid");
        assert!(e.message.contains(words), "{}: `{}` does not say `{words}`", e.field, e.message);
        e.field
    }

    #[test]
    fn a_valid_case_in_f32_with_the_defaults() {
        let v = case().validate().expect("valid");
        assert_eq!((v.poi_x, v.poi_y, v.poi_value), (vec![1.0, -4.0], vec![2.0, 0.5], vec![3.0, 0.0]));
        assert_eq!(v.states, vec![vec![[0.0, 0.0], [1.5, -2.0]], vec![[0.25, 1.0], [3.0, 4.0]]]);
        assert_eq!(v.rover_types, vec![0, 0]);
        let p = &v.params;
        assert_eq!(p.requirements, vec![2]);
        assert_eq!((p.observation_radius, p.min_distance, p.include_initial), (4.0, 1.0, true));
        assert_eq!((p.time_aggregation, p.distance_aggregation), (TimeAggregation::default(), Default::default()));

        let mut c = case();
        (c.coupling, c.requirements, c.rover_types) = (None, Some(vec![1, 2]), Some(vec![1, 0]));
        (c.observation_radius, c.min_distance, c.include_initial) = (Some(2.5), Some(0.5), Some(false));
        let v = c.validate().expect("valid");
        assert_eq!((v.rover_types, v.params.requirements), (vec![1, 0], vec![1, 2]));
        assert_eq!((v.params.observation_radius, v.params.min_distance, v.params.include_initial), (2.5, 0.5, false));
    }

    #[test]
    fn pois_errors_name_the_poi() {
        assert_eq!(error_of(|c| c.pois.clear(), "at least one POI"), "pois");
        assert_eq!(error_of(|c| c.pois[1] = vec![1.0, 2.0], "got 2 numbers"), "pois[1]");
        assert_eq!(error_of(|c| c.pois[1].push(1.0), "got 4 numbers"), "pois[1]");
        assert_eq!(error_of(|c| c.pois[1][0] = f64::NAN, "not a finite number"), "pois[1]");
        assert_eq!(error_of(|c| c.pois[0][1] = f64::INFINITY, "not a finite number"), "pois[0]");
        // Finite as `f64`, not as `f32`.
        assert_eq!(error_of(|c| c.pois[1][2] = 1e300, "not a finite number"), "pois[1]");
        assert_eq!(error_of(|c| c.pois[1][2] = -0.5, "must be >= 0"), "pois[1]");
        // A value of zero is a POI worth nothing, not an error (the valid case has one), and so
        // is a negative zero.
        let mut c = case();
        c.pois[0][2] = -0.0;
        assert!(c.validate().is_ok());
    }

    #[test]
    fn trajectory_errors_name_the_state_and_rover() {
        assert_eq!(error_of(|c| c.trajectory.clear(), "at least one state"), "trajectory");
        assert_eq!(error_of(|c| c.trajectory[0].clear(), "at least one rover"), "trajectory[0]");
        assert_eq!(error_of(|c| drop(c.trajectory[1].pop()), "ragged"), "trajectory[1]");
        assert_eq!(error_of(|c| c.trajectory[1].push(vec![0.0, 0.0]), "ragged"), "trajectory[1]");
        assert_eq!(error_of(|c| c.trajectory[1][1] = vec![1.0], "got 1 numbers"), "trajectory[1][1]");
        assert_eq!(error_of(|c| c.trajectory[0][1].push(2.0), "got 3 numbers"), "trajectory[0][1]");
        assert_eq!(error_of(|c| c.trajectory[1][0][1] = f64::NEG_INFINITY, "finite"), "trajectory[1][0]");
        assert_eq!(error_of(|c| c.trajectory[0][1][0] = -1e40, "finite"), "trajectory[0][1]");
    }

    #[test]
    fn coupling_and_types_errors_name_the_field() {
        assert_eq!(error_of(|c| c.requirements = Some(vec![2]), "not both"), "coupling");
        assert_eq!(error_of(|c| c.coupling = None, "missing"), "coupling");
        assert_eq!(error_of(|c| c.coupling = Some(0), "at least 1"), "coupling");
        assert_eq!(error_of(|c| c.rover_types = Some(vec![0, 0]), "only goes with `requirements`"), "rover_types");
        let typed = |c: &mut ScoreCase| (c.coupling, c.requirements) = (None, Some(vec![1, 1]));
        assert_eq!(error_of(typed, "needs `rover_types`"), "rover_types");
        let short = |c: &mut ScoreCase| {
            typed(c);
            c.rover_types = Some(vec![0]);
        };
        assert_eq!(error_of(short, "has 1 entries but the trajectory has 2 rovers"), "rover_types");
        let long = |c: &mut ScoreCase| {
            typed(c);
            c.rover_types = Some(vec![0, 1, 1]);
        };
        assert_eq!(error_of(long, "has 3 entries"), "rover_types");
        let none = |c: &mut ScoreCase| {
            typed(c);
            (c.requirements, c.rover_types) = (Some(vec![]), Some(vec![0, 0]));
        };
        assert_eq!(error_of(none, "at least one type"), "requirements");
        for (types, bad) in [([0, 2], 1), ([-1, 0], 0), ([1, i64::MAX], 1)] {
            let outside = |c: &mut ScoreCase| {
                typed(c);
                c.rover_types = Some(types.to_vec());
            };
            assert_eq!(error_of(outside, "outside the requirements (types 0..2)"), format!("rover_types[{bad}]"));
        }
    }

    #[test]
    fn reward_parameters_are_checked() {
        assert_eq!(error_of(|c| c.observation_radius = Some(f64::NAN), "finite"), "observation_radius");
        assert_eq!(error_of(|c| c.min_distance = Some(1e39), "finite"), "min_distance");
        // The rest is `RewardParams::validate`'s: its errors come through.
        assert_eq!(error_of(|c| c.observation_radius = Some(-1.0), "finite number > 0"), "observation_radius");
        assert_eq!(error_of(|c| c.min_distance = Some(0.0), "finite number > 0"), "min_distance");
        let needless = |c: &mut ScoreCase| {
            (c.coupling, c.requirements, c.rover_types) = (None, Some(vec![0, 0]), Some(vec![0, 1]));
        };
        assert_eq!(error_of(needless, "at least one observer"), "requirements");
    }
}
