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
        let mut cells =
            (min_sep2 > 0.0).then(|| Cells::new(width, height, domain.min_poi_separation as f64, domain.n_pois));
        for _ in 0..domain.n_pois {
            // Rejection sampling; `DomainConfig::validate` bounds the separation so this ends.
            let (x, y) = loop {
                let x = rng.random::<f64>() * width;
                let y = rng.random::<f64>() * height;
                let clear = cells.as_ref().is_none_or(|c| c.clear(x, y, &poi_x, &poi_y, min_sep2));
                if clear {
                    break (x, y);
                }
            };
            poi_x.push(x as f32);
            poi_y.push(y as f32);
            if let Some(c) = &mut cells {
                c.insert(x as f32, y as f32);
            }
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

/// The POIs placed so far, bucketed in square cells at least the separation wide: a candidate
/// closer than the separation to a POI is at most one cell away from it in each direction, so
/// [`Cells::clear`] looks at the 3 x 3 cells around the candidate, not at every POI. It is the
/// same test (`dx^2 + dy^2 >= min_sep^2` for every POI that could fail it), so the same
/// candidates are accepted and the same draws made: the worlds of a scan of every POI, bit for
/// bit (`tests/rollout.rs` compares the two), with a few tests per candidate instead of one per
/// POI placed. A one-generation run of 65,536 POIs at the largest separation the domain allows
/// took 97 s by the scan and takes 0.5 s. Without a separation nothing is tested (the scan
/// tested every POI and passed: 3.1 s -> 0.1 s at 65,536 POIs).
struct Cells {
    size: f64,
    nx: usize,
    ny: usize,
    /// The last POI inserted in each cell (`NONE` for none), row by row.
    head: Vec<u32>,
    /// Per POI, the POI inserted before it in its cell.
    next: Vec<u32>,
}

const NONE: u32 = u32::MAX;

impl Cells {
    /// Cells for `n` POIs of a `width x height` world, `min_sep > 0` apart. Cells are a little
    /// wider than `min_sep` (what `clear` needs: two points closer than it are then less than
    /// a cell apart by a margin the rounding of `v / size` cannot take away), and at least
    /// `sqrt(width height / n)` and `max(width, height) / n` wide, which keeps them to about
    /// `3 n` whatever the separation and the world's shape. (The separations
    /// `DomainConfig::validate` accepts are at most `0.8 sqrt(width height / n)`, so the cells
    /// are sized by the count.)
    fn new(width: f64, height: f64, min_sep: f64, n: usize) -> Cells {
        let n_f = n.max(1) as f64;
        let size = (1.001 * min_sep).max((width * height / n_f).sqrt()).max(width.max(height) / n_f);
        let count = |side: f64| ((side / size).ceil() as usize).max(1);
        let (nx, ny) = (count(width), count(height));
        Cells { size, nx, ny, head: vec![NONE; nx * ny], next: Vec::with_capacity(n) }
    }

    /// The cell column (row) of coordinate `v >= 0` along a side of `cells` cells. Clamped:
    /// a POI rounded to `f32` may sit on the far edge. Clamping never moves two coordinates'
    /// cells further apart, so "at most one cell away" still holds.
    fn index(&self, v: f64, cells: usize) -> usize {
        ((v / self.size) as usize).min(cells - 1)
    }

    /// Whether no POI placed so far is closer than the separation to `(x, y)`.
    fn clear(&self, x: f64, y: f64, poi_x: &[f32], poi_y: &[f32], min_sep2: f64) -> bool {
        let (cx, cy) = (self.index(x, self.nx), self.index(y, self.ny));
        for row in cy.saturating_sub(1)..=(cy + 1).min(self.ny - 1) {
            for col in cx.saturating_sub(1)..=(cx + 1).min(self.nx - 1) {
                let mut k = self.head[row * self.nx + col];
                while k != NONE {
                    let (dx, dy) = (x - poi_x[k as usize] as f64, y - poi_y[k as usize] as f64);
                    // `<`, the scan's `>=` negated: finite coordinates give no NaN.
                    if dx * dx + dy * dy < min_sep2 {
                        return false;
                    }
                    k = self.next[k as usize];
                }
            }
        }
        true
    }

    /// Records the next POI (index `next.len()`), at `(x, y)`.
    fn insert(&mut self, x: f32, y: f32) {
        let cell = self.index(y as f64, self.ny) * self.nx + self.index(x as f64, self.nx);
        self.next.push(self.head[cell]);
        self.head[cell] = (self.next.len() - 1) as u32;
    }
}
