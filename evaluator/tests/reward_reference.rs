//! The fast reward path equals the line-by-line reference.

mod common;

use common::{Case, close};
use proptest::prelude::*;
use stepstone_shared::{DistanceAggregation, RewardKind, RewardParams, TimeAggregation};

/// Random cases; with `snap`, coordinates sit on a 0.5 grid so that ties, several rovers at one
/// point, distances under `d_min` and distances exactly at the radius come up often (and are
/// computed exactly in both `f32` and `f64`).
fn case() -> impl Strategy<Value = Case> {
    (1usize..=4, 1usize..=9, 1usize..=6, 1usize..=5, any::<bool>()).prop_flat_map(
        |(n_types, n, n_pois, n_states, snap)| {
            let coord = move || (0.0f32..12.0).prop_map(move |v| if snap { (v * 2.0).round() / 2.0 } else { v });
            (
                prop::collection::vec(0..n_types as u8, n),
                prop::collection::vec(0u32..=5, n_types),
                prop::collection::vec((coord(), coord(), 1u32..=10), n_pois),
                prop::collection::vec(prop::collection::vec((coord(), coord()), n), n_states),
                (
                    any::<bool>(),
                    0usize..3,
                    any::<bool>(),
                    prop::sample::select(vec![4.0f32, 2.5]),
                    prop::sample::select(vec![1.0f32, 0.5]),
                ),
            )
                .prop_map(
                    |(types, mut requirements, pois, states, (initial, time, dist, radius, d_min))| {
                        if requirements.iter().sum::<u32>() == 0 {
                            requirements[0] = 1;
                        }
                        Case {
                            pois: pois.into_iter().map(|(x, y, v)| (x, y, v as f32)).collect(),
                            states: states.into_iter().map(|s| s.into_iter().map(|(x, y)| [x, y]).collect()).collect(),
                            types,
                            params: RewardParams {
                                requirements,
                                observation_radius: radius,
                                min_distance: d_min,
                                include_initial: initial,
                                time_aggregation: [TimeAggregation::Max, TimeAggregation::Final, TimeAggregation::Sum]
                                    [time],
                                distance_aggregation: if dist {
                                    DistanceAggregation::Mean
                                } else {
                                    DistanceAggregation::Sum
                                },
                            },
                        }
                    },
                )
        },
    )
}

/// The engine's default paths (the one-type path where it applies) and its general path
/// give the same bits for `kinds`, G computations included.
fn assert_paths_agree(case: &Case, kinds: &[RewardKind]) -> Result<(), TestCaseError> {
    for &kind in kinds {
        let ((g1, one), (g2, general)) = (case.fast(kind), case.general(kind));
        prop_assert_eq!(g1.to_bits(), g2.to_bits());
        for (i, (a, b)) in one.iter().zip(&general).enumerate() {
            prop_assert_eq!(
                (a.d.to_bits(), a.dpp.to_bits(), a.c, a.g_calls, a.g_computed),
                (b.d.to_bits(), b.dpp.to_bits(), b.c, b.g_calls, b.g_computed),
                "rover {}, {:?}: one-type {:?}, general {:?}",
                i,
                kind,
                a,
                b
            );
        }
    }
    Ok(())
}

fn assert_matches_reference(case: &Case) -> Result<(), TestCaseError> {
    let (g, fast) = case.fast(RewardKind::Dpp);
    let reference = case.reference();
    let g_ref = reference[0].g;
    prop_assert!(close(g, g_ref, g_ref), "G {g} vs {g_ref}");
    for (i, (f, r)) in fast.iter().zip(&reference).enumerate() {
        prop_assert!(close(f.d, r.d, g_ref), "rover {i}: D {} vs {}", f.d, r.d);
        // `c_i` and D++ are exact, except where a `D++^n` Algorithm 3/4 compares with D
        // equals it: there the strict `D++^n > D` is decided by rounding (seen: the f64
        // reference 2e-16 above D at the sweep's end, and `D++^(N-1)` = D exactly, 7/3/7 =
        // 1/3, where f32 stops with c = 0 and f64 goes on to c = 2).
        if f.c != r.c {
            let tol = 1e-5 * g_ref.abs().max(1.0);
            prop_assert!(case.decided_by_a_tie(i, r.d, tol), "rover {}: c (fast {:?}, reference {:?})", i, f, r);
        } else {
            prop_assert!(close(f.dpp, r.dpp, g_ref), "rover {i}: Dpp {} vs {}", f.dpp, r.dpp);
        }
        prop_assert_eq!(f.g_calls, f.c + 3);
    }
    // The one-type path (one type) or the path for a constant number of types (2 to 4) and
    // the general path give the same bits, G computations included.
    assert_paths_agree(case, &[RewardKind::D, RewardKind::Dpp])?;
    // Asking for less gives the same numbers for what was asked.
    let (_, only_d) = case.fast(RewardKind::D);
    let (_, only_g) = case.fast(RewardKind::G);
    for ((a, d), g) in fast.iter().zip(&only_d).zip(&only_g) {
        prop_assert_eq!(a.d, d.d);
        prop_assert_eq!(a.g, g.g);
        prop_assert_eq!((d.g_calls, g.g_calls), (2, 1));
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4000))]
    #[test]
    fn fast_rewards_equal_the_reference(case in case()) {
        assert_matches_reference(&case)?;
    }
}

/// One rover type, every requirement the one-type path takes (1..=9), rovers crowded into a
/// small square so that large requirements are met.
fn crowded_one_type_case() -> impl Strategy<Value = Case> {
    (1u32..=9, 1usize..=12, 1usize..=4, 1usize..=4, any::<bool>()).prop_flat_map(|(need, n, n_pois, n_states, snap)| {
        let coord = move || (0.0f32..6.0).prop_map(move |v| if snap { (v * 2.0).round() / 2.0 } else { v });
        (
            prop::collection::vec((coord(), coord(), 1u32..=10), n_pois),
            prop::collection::vec(prop::collection::vec((coord(), coord()), n), n_states),
            0usize..3,
            any::<bool>(),
        )
            .prop_map(move |(pois, states, time, mean)| {
                let mut params = RewardParams::with_coupling(need);
                params.time_aggregation = [TimeAggregation::Max, TimeAggregation::Final, TimeAggregation::Sum][time];
                if !mean {
                    params.distance_aggregation = DistanceAggregation::Sum;
                }
                Case {
                    pois: pois.into_iter().map(|(x, y, v)| (x, y, v as f32)).collect(),
                    states: states.into_iter().map(|s| s.into_iter().map(|(x, y)| [x, y]).collect()).collect(),
                    types: vec![0; n],
                    params,
                }
            })
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1500))]
    /// The one-type path (one copy of its code per requirement) gives the general path's
    /// bits for every requirement it takes.
    #[test]
    fn one_type_path_equals_general_path_for_every_requirement(case in crowded_one_type_case()) {
        assert_paths_agree(&case, &RewardKind::ALL)?;
    }
}

/// The crowded cases do exercise large requirements: many of them have G > 0.
#[test]
fn crowded_cases_often_meet_large_requirements() {
    use proptest::strategy::ValueTree;
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    let (mut large, mut met) = (0, 0);
    for _ in 0..2000 {
        let case = crowded_one_type_case().new_tree(&mut runner).unwrap().current();
        if case.params.requirements[0] >= 6 {
            large += 1;
            met += usize::from(case.fast(RewardKind::G).0 > 0.0);
        }
    }
    assert!(met * 5 >= large, "G > 0 in {met} of {large} cases with a requirement of 6 or more");
}

fn homogeneous(coupling: u32, pois: Vec<(f32, f32, f32)>, states: Vec<Vec<[f32; 2]>>) -> Case {
    let n = states[0].len();
    Case { pois, states, types: vec![0; n], params: RewardParams::with_coupling(coupling) }
}

/// The toy case of the peers note: one rover at distance 2 from a POI of value 6, coupling 3,
/// three others far away: `Dpp^2 = (6/2 - 0) / 2 = 1.5`, `c_i = 2`.
#[test]
fn regression_peers_toy_case() {
    let state = vec![[2.0, 0.0], [50.0, 50.0], [60.0, 50.0], [70.0, 50.0]];
    let case = homogeneous(3, vec![(0.0, 0.0, 6.0)], vec![state.clone(), state]);
    let (g, out) = case.fast(RewardKind::Dpp);
    assert_eq!(g, 0.0);
    assert_eq!((out[0].d, out[0].dpp, out[0].c, out[0].g_calls), (0.0, 1.5, 2, 5));
    // The far rovers observe nothing: D, with no partners.
    assert_eq!((out[1].dpp, out[1].c, out[1].g_calls), (0.0, 0, 3));
    assert_eq!(case.reference()[0].dpp, 1.5);
}

/// Regression for trajectories recorded by appending one mutable state: the max over states
/// must see every state, not only the last.
#[test]
fn regression_every_state_counts() {
    let near = vec![[1.0, 0.0], [0.0, 1.0]];
    let far = vec![[20.0, 0.0], [0.0, 20.0]];
    let case = homogeneous(2, vec![(0.0, 0.0, 4.0)], vec![far.clone(), near, far]);
    let (g, out) = case.fast(RewardKind::Dpp);
    assert_eq!(g, 4.0);
    assert_eq!(out[0].d, 4.0);
    let mut final_only = case.clone();
    final_only.params.time_aggregation = TimeAggregation::Final;
    assert_eq!(final_only.fast(RewardKind::G).0, 0.0);
}

/// Regression for sweeps with an off-by-one divisor or that stop at `C - 2`: with coupling 4
/// and a lone rover, D++ needs exactly 3 partners and divides by 3.
#[test]
fn regression_dpp_sweep_reaches_c_minus_one_and_divides_by_n() {
    let mut state = vec![[1.5, 0.0]];
    state.extend((0..5).map(|k| [100.0 + k as f32, 100.0]));
    let case = homogeneous(4, vec![(0.0, 0.0, 9.0)], vec![state]);
    let (_, out) = case.fast(RewardKind::Dpp);
    assert_eq!(out[0].c, 3);
    assert!((out[0].dpp - 9.0 / 1.5 / 3.0).abs() < 1e-6);
}

/// Regression for counters kept per POI instead of per state: two rovers that reach a POI at
/// different states never observe it together.
#[test]
fn regression_observers_are_counted_per_state() {
    let case =
        homogeneous(2, vec![(0.0, 0.0, 5.0)], vec![vec![[1.0, 0.0], [30.0, 0.0]], vec![[30.0, 0.0], [1.0, 0.0]]]);
    assert_eq!(case.fast(RewardKind::G).0, 0.0);
}

#[test]
fn heterogeneous_team_needs_every_type() {
    // req [1, 1]: a type-0 and a type-1 rover at distances 1 and 3: V / mean(1, 3) = 8 / 2.
    let state = vec![[1.0, 0.0], [0.0, 3.0], [0.0, 2.0]];
    let case = Case {
        pois: vec![(0.0, 0.0, 8.0)],
        states: vec![state],
        types: vec![0, 1, 0],
        params: RewardParams::with_requirements(vec![1, 1]),
    };
    let (g, out) = case.fast(RewardKind::Dpp);
    assert_eq!(g, 4.0);
    // Removing rover 0 leaves rover 2 (distance 2): 8 / 2.5; removing the only type-1 rover
    // loses the POI.
    assert!((out[0].d - (4.0 - 8.0 / 2.5)).abs() < 1e-6);
    assert_eq!(out[1].d, 4.0);
    assert_eq!(out[1].c, 0);
    let reference = case.reference();
    for (f, r) in out.iter().zip(&reference) {
        assert!(close(f.dpp, r.dpp, 4.0) && f.c == r.c, "{f:?} {r:?}");
    }
}

/// Regression for a D++ sweep bounded by the full team's counterfactual where the sweep adds
/// more of a type than the team has (Algorithm 4 adds one of every type in turn). req [3, 2];
/// rovers 0 and 1 of type 0, three of type 1 far away; a POI of value 4. Rover 0 is at distance
/// 2 at t = 0, beside rover 1 (1.5), and at distance 1 at t = 1, alone. The full team's
/// counterfactual (one more of type 0, two of type 1) meets the requirement only at t = 0; the
/// sweep's fourth step (two of each type) meets it at t = 1 too, where all five distances are
/// 1: `Dpp = (4 / 1 - 0) / 4 = 1`, `c = 4`. Bounded by the full team's values, t = 1 would be
/// passed over (4 / 1.9 / 4 instead).
#[test]
fn regression_dpp_sweep_past_the_full_team_of_a_type() {
    let far = [[50.0, 50.0], [60.0, 50.0], [70.0, 50.0]];
    let state = |rover0: [f32; 2], rover1: [f32; 2]| [vec![rover0, rover1], far.to_vec()].concat();
    let case = Case {
        pois: vec![(0.0, 0.0, 4.0)],
        states: vec![state([2.0, 0.0], [0.0, 1.5]), state([1.0, 0.0], [30.0, 0.0])],
        types: vec![0, 0, 1, 1, 1],
        params: RewardParams::with_requirements(vec![3, 2]),
    };
    let (g, out) = case.fast(RewardKind::Dpp);
    assert_eq!((g, out[0].d, out[0].dpp, out[0].c, out[0].g_calls), (0.0, 0.0, 1.0, 4, 7));
    let (_, general) = case.general(RewardKind::Dpp);
    let reference = case.reference();
    for (i, ((f, s), r)) in out.iter().zip(&general).zip(&reference).enumerate() {
        assert_eq!((f.dpp.to_bits(), f.c, f.g_computed), (s.dpp.to_bits(), s.c, s.g_computed), "rover {i}");
        assert!(close(f.dpp, r.dpp, 4.0) && f.c == r.c, "rover {i}: {f:?} {r:?}");
    }
}

#[test]
fn team_too_small_for_the_requirement_scores_zero_and_team_of_one_gets_d() {
    let case = homogeneous(3, vec![(0.0, 0.0, 5.0)], vec![vec![[1.0, 0.0]]]);
    let (g, out) = case.fast(RewardKind::Dpp);
    assert_eq!((g, out[0].d, out[0].dpp, out[0].c, out[0].g_calls), (0.0, 0.0, 0.0, 0, 3));
    let single = homogeneous(1, vec![(0.0, 0.0, 5.0)], vec![vec![[2.0, 0.0]]]);
    let (_, out) = single.fast(RewardKind::Dpp);
    assert_eq!((out[0].d, out[0].dpp, out[0].c), (2.5, 2.5, 0));
}

#[test]
fn g_call_counts_follow_table_3_1() {
    let state = vec![[2.0, 0.0], [50.0, 50.0], [60.0, 50.0], [70.0, 50.0]];
    let case = homogeneous(3, vec![(0.0, 0.0, 6.0)], vec![state]);
    let (_, g) = case.fast(RewardKind::G);
    let (_, d) = case.fast(RewardKind::D);
    let (_, dpp) = case.fast(RewardKind::Dpp);
    assert!(g.iter().all(|a| a.g_calls == 1));
    assert!(d.iter().all(|a| a.g_calls == 2));
    let calls: Vec<u32> = dpp.iter().map(|a| a.g_calls).collect();
    assert_eq!(calls, vec![5, 3, 3, 3]);
    // What was really computed: rover 0 computed G, G(z_-0) and G(z_+n) for the saturated
    // partner counts 2 (= full, capped at C - 1) and 1; the far rovers only G.
    let computed: Vec<u32> = dpp.iter().map(|a| a.g_computed).collect();
    assert_eq!(computed, vec![4, 1, 1, 1]);
}
