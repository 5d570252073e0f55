//! Recorded trajectories: rover positions at every state `t = 0..=T`.

/// Positions of `n_rovers` rovers at `n_states` states, struct-of-arrays, state-major:
/// rover `j` at state `t` is at `(x[t * n_rovers + j], y[t * n_rovers + j])`. Every state is
/// its own row: nothing is shared between states.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    pub n_rovers: usize,
    pub n_states: usize,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
}

impl Trajectory {
    /// An all-zero trajectory of the given shape.
    pub fn new(n_rovers: usize, n_states: usize) -> Trajectory {
        Trajectory { n_rovers, n_states, x: vec![0.0; n_rovers * n_states], y: vec![0.0; n_rovers * n_states] }
    }

    /// Builds a trajectory from `states[t][j] = [x, y]`; every state must have the same length.
    pub fn from_states(states: &[Vec<[f32; 2]>]) -> Trajectory {
        let n_rovers = states.first().map_or(0, Vec::len);
        let mut traj = Trajectory::new(n_rovers, states.len());
        for (t, state) in states.iter().enumerate() {
            assert_eq!(state.len(), n_rovers, "ragged trajectory");
            for (j, p) in state.iter().enumerate() {
                traj.x[t * n_rovers + j] = p[0];
                traj.y[t * n_rovers + j] = p[1];
            }
        }
        traj
    }

    /// Rover `j`'s position at state `t`.
    pub fn position(&self, t: usize, j: usize) -> [f32; 2] {
        [self.x[t * self.n_rovers + j], self.y[t * self.n_rovers + j]]
    }

    /// The positions of state `t`, as `(xs, ys)`.
    pub fn state(&self, t: usize) -> (&[f32], &[f32]) {
        let range = t * self.n_rovers..(t + 1) * self.n_rovers;
        (&self.x[range.clone()], &self.y[range])
    }

    /// `states[t][j] = [x, y]`.
    pub fn to_states(&self) -> Vec<Vec<[f32; 2]>> {
        (0..self.n_states).map(|t| (0..self.n_rovers).map(|j| self.position(t, j)).collect()).collect()
    }
}
