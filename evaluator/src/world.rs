//! Worlds: POIs and rover start states, drawn once per trial from the trial seed (SPEC 1).

use rand::RngExt;
use stepstone_shared::rng::{Stream, stream_rng};
use stepstone_shared::{Domain, PoiValues};

/// POIs and rover start states, struct-of-arrays.
#[derive(Clone, Debug, PartialEq)]
pub struct World {
    pub poi_x: Vec<f32>,
    pub poi_y: Vec<f32>,
    pub poi_value: Vec<f32>,
    pub start_x: Vec<f32>,
    pub start_y: Vec<f32>,
    /// Start headings in radians, `[0, 2pi)`.
    pub start_heading: Vec<f32>,
    /// Their cosines and sines (in `f64`, rounded to `f32`): every rollout's start headings,
    /// computed once per world rather than per team or lane group.
    pub start_cos: Vec<f32>,
    pub start_sin: Vec<f32>,
    /// Type of every rover.
    pub rover_types: Vec<u8>,
}

impl World {
    /// Draws the world of `domain` for the trial seeded `seed` (stream [`Stream::World`]).
    pub fn generate(domain: &Domain, seed: u64) -> World {
        let mut rng = stream_rng(seed, Stream::World, 0);
        let (width, height) = (domain.width as f64, domain.height as f64);
        let min_sep2 = (domain.min_poi_separation as f64).powi(2);
        let mut poi_x = Vec::with_capacity(domain.n_pois);
        let mut poi_y = Vec::with_capacity(domain.n_pois);
        let mut poi_value = Vec::with_capacity(domain.n_pois);
        for _ in 0..domain.n_pois {
            // Rejection sampling; `DomainConfig::validate` bounds the separation so this ends.
            let (x, y) = loop {
                let x = rng.random::<f64>() * width;
                let y = rng.random::<f64>() * height;
                let clear = poi_x.iter().zip(&poi_y).all(|(&px, &py): (&f32, &f32)| {
                    let (dx, dy) = (x - px as f64, y - py as f64);
                    dx * dx + dy * dy >= min_sep2
                });
                if clear {
                    break (x, y);
                }
            };
            poi_x.push(x as f32);
            poi_y.push(y as f32);
            poi_value.push(match domain.poi_value {
                PoiValues::Fixed(v) => v,
                PoiValues::UniformInt { min, max } => rng.random_range(min..=max) as f32,
            });
        }
        let n = domain.n_rovers();
        let side = domain.start_box as f64;
        let (x0, y0) = (width / 2.0 - side / 2.0, height / 2.0 - side / 2.0);
        let mut start_x = Vec::with_capacity(n);
        let mut start_y = Vec::with_capacity(n);
        let mut start_heading = Vec::with_capacity(n);
        for _ in 0..n {
            start_x.push((x0 + rng.random::<f64>() * side) as f32);
            start_y.push((y0 + rng.random::<f64>() * side) as f32);
            start_heading.push((rng.random::<f64>() * std::f64::consts::TAU) as f32);
        }
        let start_cos = start_heading.iter().map(|&h| (h as f64).cos() as f32).collect();
        let start_sin = start_heading.iter().map(|&h| (h as f64).sin() as f32).collect();
        World {
            poi_x,
            poi_y,
            poi_value,
            start_x,
            start_y,
            start_heading,
            start_cos,
            start_sin,
            rover_types: domain.rover_types.clone(),
        }
    }

    pub fn n_pois(&self) -> usize {
        self.poi_x.len()
    }

    pub fn n_rovers(&self) -> usize {
        self.start_x.len()
    }
}
