//! The lane path of the rewards ([`LaneScorer`]) gives, lane by lane, the bits the reward
//! engine gives each lane's trajectory alone.

use proptest::prelude::*;
use stepstone_evaluator::kernel::LANES;
use stepstone_evaluator::lanemath::Lanes;
use stepstone_evaluator::reward::LaneScorer;
use stepstone_evaluator::{PoiView, RewardEngine, Trajectory};
use stepstone_shared::{AgentOutcome, DistanceAggregation, RewardKind, RewardParams, TimeAggregation};

fn bits(out: &[AgentOutcome]) -> Vec<u32> {
    out.iter().flat_map(|o| [o.g.to_bits(), o.d.to_bits(), o.dpp.to_bits(), o.c, o.g_calls, o.g_computed]).collect()
}

#[derive(Clone, Debug)]
struct LaneCase {
    n: usize,
    teams: usize,
    pois: Vec<(f32, f32, f32)>,
    /// `n_states x n` lane rows.
    xs: Vec<Lanes>,
    ys: Vec<Lanes>,
    params: RewardParams,
    kind: RewardKind,
    wide: bool,
}

/// Random lane trajectories; with `snap`, coordinates on a 0.5 grid, so that equal distances
/// (ties in rank), rovers at one point and distances under `d_min` come up often.
fn lane_case() -> impl Strategy<Value = LaneCase> {
    (1usize..=13, 1usize..=LANES, 1usize..=5, 1usize..=6, any::<bool>()).prop_flat_map(
        |(n, teams, n_pois, n_states, snap)| {
            let coord = move || (0.0f32..10.0).prop_map(move |v| if snap { (v * 2.0).round() / 2.0 } else { v });
            let rows = n_states * n;
            (
                prop::collection::vec((coord(), coord(), 1u32..=10), n_pois),
                prop::collection::vec(prop::array::uniform16(coord()), rows),
                prop::collection::vec(prop::array::uniform16(coord()), rows),
                (1u32..=9, any::<bool>(), any::<bool>(), prop::sample::select(vec![4.0f32, 2.5])),
                (prop::sample::select(vec![1.0f32, 0.5]), 0usize..3, any::<bool>()),
            )
                .prop_map(move |(pois, xs, ys, (need, initial, sum, radius), (d_min, kind, wide))| {
                    LaneCase {
                        n,
                        teams,
                        pois: pois.into_iter().map(|(x, y, v)| (x, y, v as f32)).collect(),
                        xs,
                        ys,
                        params: RewardParams {
                            requirements: vec![need],
                            observation_radius: radius,
                            min_distance: d_min,
                            include_initial: initial,
                            time_aggregation: TimeAggregation::Max,
                            distance_aggregation: if sum {
                                DistanceAggregation::Sum
                            } else {
                                DistanceAggregation::Mean
                            },
                        },
                        kind: [RewardKind::G, RewardKind::D, RewardKind::Dpp][kind],
                        wide,
                    }
                })
        },
    )
}

fn check(case: &LaneCase, scorer: &mut LaneScorer) -> Result<(), TestCaseError> {
    let (n, teams) = (case.n, case.teams);
    let (px, py, pv): (Vec<f32>, Vec<f32>, Vec<f32>) = (
        case.pois.iter().map(|p| p.0).collect(),
        case.pois.iter().map(|p| p.1).collect(),
        case.pois.iter().map(|p| p.2).collect(),
    );
    let pois = PoiView { x: &px, y: &py, value: &pv };
    let mut got = vec![AgentOutcome::default(); teams * n];
    scorer.score(case.wide, pois, &case.xs, &case.ys, n, &case.params, case.kind, teams, &mut got);
    let types = vec![0u8; n];
    let n_states = case.xs.len() / n;
    for l in 0..teams {
        let states: Vec<Vec<[f32; 2]>> =
            (0..n_states).map(|t| (0..n).map(|j| [case.xs[t * n + j][l], case.ys[t * n + j][l]]).collect()).collect();
        let traj = Trajectory::from_states(&states);
        let mut want = vec![AgentOutcome::default(); n];
        RewardEngine::new().score(pois, &traj, &types, &case.params, case.kind, &mut want);
        prop_assert_eq!(
            bits(&got[l * n..(l + 1) * n]),
            bits(&want),
            "lane {}: {:?} vs {:?}",
            l,
            &got[l * n..(l + 1) * n],
            want
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 600, ..ProptestConfig::default() })]

    #[test]
    fn lane_rewards_equal_the_engine_lane_by_lane(case in lane_case()) {
        check(&case, &mut LaneScorer::new())?;
    }

    /// One scorer reused across settings of other sizes: nothing from the last call leaks.
    #[test]
    fn a_reused_scorer_gives_the_same_bits(a in lane_case(), b in lane_case()) {
        let mut scorer = LaneScorer::new();
        check(&a, &mut scorer)?;
        check(&b, &mut scorer)?;
        check(&a, &mut scorer)?;
    }
}

#[test]
fn the_lane_path_takes_one_type_max_settings_only() {
    let mut p = RewardParams::with_coupling(3);
    assert!(LaneScorer::handles(&p));
    p.time_aggregation = TimeAggregation::Sum;
    assert!(!LaneScorer::handles(&p));
    assert!(!LaneScorer::handles(&RewardParams::with_coupling(10)));
    assert!(!LaneScorer::handles(&RewardParams::with_requirements(vec![1, 1, 3])));
    assert!(LaneScorer::handles(&RewardParams::with_coupling(9)));
}
