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
