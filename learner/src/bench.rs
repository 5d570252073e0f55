//! `stepstone bench`: team evaluations per second of the fast path and of the scalar
//! reference, in one run, for G, D and D++.

use std::time::{Duration, Instant};

use rand::RngExt;
use rand_distr::StandardNormal;
use serde::Serialize;
use stepstone_evaluator::reference;
use stepstone_evaluator::{Batch, Evaluator, World};
use stepstone_shared::rng::{Stream, stream_rng};
use stepstone_shared::{AgentOutcome, Domain, DomainConfig, RewardKind};

/// The benchmark setting.
#[derive(Clone, Debug, Serialize)]
pub struct Setting {
    pub rovers: u32,
    pub pois: u32,
    pub coupling: u32,
    pub steps: u32,
    pub hidden: u32,
    pub teams: u32,
    pub kernel: String,
    pub cpu: String,
}

/// Rates in team evaluations per second.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Rates {
    #[serde(rename = "G")]
    pub g: f64,
    #[serde(rename = "D")]
    pub d: f64,
    #[serde(rename = "Dpp")]
    pub dpp: f64,
}

impl Rates {
    fn set(&mut self, kind: RewardKind, rate: f64) {
        match kind {
            RewardKind::G => self.g = rate,
            RewardKind::D => self.d = rate,
            RewardKind::Dpp => self.dpp = rate,
        }
    }

    pub fn get(&self, kind: RewardKind) -> f64 {
        match kind {
            RewardKind::G => self.g,
            RewardKind::D => self.d,
            RewardKind::Dpp => self.dpp,
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub setting: Setting,
    pub fast: Rates,
    pub reference: Rates,
}

impl Setting {
    pub fn standard() -> Setting {
        Setting {
            rovers: 12,
            pois: 10,
            coupling: 3,
            steps: 20,
            hidden: 9,
            teams: 30,
            kernel: stepstone_evaluator::Kernel::best().name().to_string(),
            cpu: String::new(),
        }
    }

    pub fn domain(&self) -> Result<Domain, stepstone_shared::ConfigError> {
        DomainConfig {
            rovers: vec![self.rovers],
            pois: self.pois,
            coupling: Some(self.coupling),
            steps: self.steps,
            hidden: self.hidden,
            ..DomainConfig::default()
        }
        .validate()
    }
}

/// `N(0, 1)` weights for `teams` teams.
pub fn random_weights(domain: &Domain, teams: usize, seed: u64) -> Vec<f32> {
    let mut rng = stream_rng(seed, Stream::Init, 0);
    (0..teams * domain.n_rovers() * domain.n_weights()).map(|_| rng.sample::<f32, _>(StandardNormal)).collect()
}

/// Runs `body` (which evaluates `per_call` teams) repeatedly for about `budget`, in rounds,
/// and returns the median rate over rounds, in teams per second.
fn rate(budget: Duration, per_call: usize, mut body: impl FnMut()) -> f64 {
    body(); // warm-up
    let start = Instant::now();
    let mut rounds = Vec::new();
    while start.elapsed() < budget || rounds.len() < 3 {
        let t = Instant::now();
        let mut calls = 0;
        while t.elapsed() < budget / 10 || calls == 0 {
            body();
            calls += 1;
        }
        rounds.push((calls * per_call) as f64 / t.elapsed().as_secs_f64());
    }
    rounds.sort_by(f64::total_cmp);
    rounds[rounds.len() / 2]
}

/// Measures the fast path and the reference on `setting`, `budget` per measurement.
pub fn run(setting: &Setting, budget: Duration, with_reference: bool) -> Result<Report, String> {
    let domain = setting.domain().map_err(|e| e.to_string())?;
    let world = World::generate(&domain, 1);
    let teams = setting.teams as usize;
    let weights = random_weights(&domain, teams, 1);
    let failed = vec![false; domain.n_rovers()];
    let mut fast = Rates::default();
    let mut slow = Rates::default();
    let kernel = stepstone_evaluator::Kernel::from_name(&setting.kernel).ok_or("unknown kernel")?;
    let mut evaluator = Evaluator::new(&domain, world.clone()).with_kernel(kernel).ok_or("kernel does not run here")?;
    let mut out = vec![AgentOutcome::default(); teams * domain.n_rovers()];
    let pois = reference::pois_of(&world);
    let types: Vec<usize> = world.rover_types.iter().map(|&t| t as usize).collect();
    let team_len = domain.n_rovers() * domain.n_weights();
    for kind in RewardKind::ALL {
        let batch = Batch { weights: &weights, failed: &failed, kind };
        evaluator.check(&batch, out.len()).map_err(|e| e.to_string())?;
        fast.set(
            kind,
            rate(budget, teams, || {
                evaluator.evaluate(&batch, &mut out).expect("checked");
                std::hint::black_box(&out);
            }),
        );
        if !with_reference {
            continue;
        }
        // The reference evaluates one team per call, cycling through the batch.
        let mut next = 0;
        slow.set(
            kind,
            rate(budget, 1, || {
                let team = &weights[next * team_len..(next + 1) * team_len];
                next = (next + 1) % teams;
                let states = reference::rollout(&domain, &world, team, &failed);
                let params = &domain.reward;
                let value = match kind {
                    RewardKind::G => {
                        reference::global(&pois, &states, &types, params, &reference::Counterfactual::None)
                    }
                    RewardKind::D => {
                        (0..types.len()).map(|i| reference::difference(&pois, &states, &types, params, i)).sum()
                    }
                    RewardKind::Dpp => {
                        (0..types.len()).map(|i| reference::rewards(&pois, &states, &types, params, i).dpp).sum()
                    }
                };
                std::hint::black_box(value);
            }),
        );
    }
    let mut setting = setting.clone();
    setting.cpu = crate::results::cpu_model();
    Ok(Report { setting, fast, reference: slow })
}

/// One end-to-end measurement.
#[derive(Clone, Debug, Serialize)]
pub struct EndToEnd {
    pub mode: String,
    pub teams_per_batch: u32,
    /// Team evaluations per second (D++), all client threads together.
    pub rate: f64,
    /// This rate over the in-process single-thread rate at the same batch size: the median,
    /// over rounds, of the two rates' ratio in each round (see `paired_ratio`).
    pub speedup: f64,
    /// This rate over the 1-evaluator-process rate at the same batch size (pool modes), as
    /// `speedup`.
    pub vs_one_process: Option<f64>,
    /// The transport's time over the evaluation time (multi-process modes): what the learner's
    /// threads spent loaning, sending and announcing batch samples and taking the results in
    /// and out, over the evaluator processes' time (wall time x processes). The median over
    /// rounds.
    pub transport_share: Option<f64>,
    /// As `transport_share`, the time the learner's threads spent writing the teams' weights
    /// into the samples: a learner's mutation writes them there (the zero-copy path); here
    /// they are copied from the client's weights, as `Session::evaluate` does.
    pub write_share: Option<f64>,
    /// The learner process's CPU time (user and system, all its threads) over the evaluator
    /// processes' time (pool modes): the writing and the transport, and what the timers of
    /// both leave out (blocking waits' system calls, wake-ups, the dispatcher). With as many
    /// processes as cores it is CPU the evaluators do not get. The median over rounds.
    pub learner_cpu_share: Option<f64>,
}

/// CPU time this process has used (user and system, all threads, ended ones included).
fn process_cpu() -> Duration {
    // SAFETY: `rusage` is plain integers, for which all zeros is a valid value.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `usage` is a valid out-pointer; `RUSAGE_SELF` covers the calling process.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    if rc != 0 {
        return Duration::ZERO;
    }
    let time = |t: libc::timeval| Duration::new(t.tv_sec as u64, t.tv_usec as u32 * 1000);
    time(usage.ru_utime) + time(usage.ru_stime)
}

/// The world seed of every end-to-end session. Every mode evaluates the same teams in the same
/// world: the cost of a team depends on its world (how many rovers come near POIs), so modes
/// that cycled through different worlds would compare different work.
const END_TO_END_WORLD: u64 = 100;

/// Team evaluations per second through `backend`, with `clients` threads each evaluating
/// batches of `teams` teams in a session of its own (the same world), for about `budget`.
fn backend_rate(
    backend: &dyn crate::eval::Backend,
    domain: &Domain,
    teams: usize,
    clients: usize,
    budget: Duration,
) -> Result<f64, String> {
    let weights = random_weights(domain, teams, 3);
    let failed = vec![false; domain.n_rovers()];
    let counts: Vec<Result<(usize, Duration), String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..clients)
            .map(|_| {
                let (weights, failed) = (&weights, &failed);
                scope.spawn(move || -> Result<(usize, Duration), String> {
                    let mut session = backend.open(domain, END_TO_END_WORLD).map_err(|e| format!("{e:#}"))?;
                    let mut out = vec![AgentOutcome::default(); teams * domain.n_rovers()];
                    // The world reaches the evaluators with the first batch: not timed.
                    session.evaluate(weights, failed, RewardKind::Dpp, &mut out).map_err(|e| format!("{e:#}"))?;
                    let start = Instant::now();
                    let mut done = 0;
                    while start.elapsed() < budget {
                        session.evaluate(weights, failed, RewardKind::Dpp, &mut out).map_err(|e| format!("{e:#}"))?;
                        done += teams;
                    }
                    Ok((done, start.elapsed()))
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err("client thread panicked".into()))).collect()
    });
    // Every client's own rate, summed: clients start a little apart.
    let rates = counts.into_iter().collect::<Result<Vec<_>, _>>()?;
    Ok(rates.iter().map(|&(done, elapsed)| done as f64 / elapsed.as_secs_f64()).sum())
}

/// Rounds of the end-to-end measurement: every mode measured once per round, in turn, so a
/// change in the machine's load reaches every mode alike; rates are medians over rounds, ratios
/// medians of each round's ratio ([`paired_ratio`]).
const END_TO_END_ROUNDS: usize = 5;

/// The median over rounds of `a[r] / b[r]`: modes measured one after the other in a round see
/// nearly the same load on the host, so a load that drifts over the rounds cancels in each
/// round's ratio (a ratio of the two modes' medians mixes rounds of different load).
fn paired_ratio(a: &[f64], b: &[f64]) -> f64 {
    median(a.iter().zip(b).map(|(a, b)| a / b).collect())
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 { values[n / 2] } else { (values[n / 2 - 1] + values[n / 2]) / 2.0 }
}

/// In-process single thread, in-process two threads, 1 and 2 evaluator processes, at each
/// batch size; `budget` per mode and batch size, spread over `END_TO_END_ROUNDS` interleaved
/// rounds. The two in-process threads (a session each, nothing shared, the OS spreads them
/// over the cores) measure what the machine's two cores give at that moment: on a shared host
/// that is often less than twice one, and it is the most the 2-process mode can reach.
pub fn end_to_end(
    sizes: &[u32],
    budget: Duration,
    kernel: stepstone_evaluator::Kernel,
) -> Result<Vec<EndToEnd>, String> {
    let domain = Setting::standard().domain().map_err(|e| e.to_string())?;
    let local = crate::eval::InProcess { parallel_teams: false, kernel };
    let mut pools = Vec::new();
    for processes in [1usize, 2] {
        let mut options = crate::ipc::PoolOptions::new(processes);
        options.kernel = kernel;
        let pool = crate::ipc::ProcessPool::start(options).map_err(|e| format!("{e:#}"))?;
        pool.wait_for_evaluators(processes, Duration::from_secs(20)).map_err(|e| format!("{e:#}"))?;
        pools.push((processes, pool));
    }
    let slice = budget / END_TO_END_ROUNDS as u32;
    let mut rows = Vec::new();
    for &teams in sizes {
        let teams_usize = teams as usize;
        // Per mode (in-process with 1 and 2 threads, then each pool): rates, one per round;
        // per pool: transport, writing and learner CPU shares, one per round.
        const LOCAL_MODES: usize = 2;
        let mut rates = vec![Vec::new(); LOCAL_MODES + pools.len()];
        let mut shares = vec![Vec::new(); pools.len()];
        let mut writes = vec![Vec::new(); pools.len()];
        let mut learner_cpu = vec![Vec::new(); pools.len()];
        for _ in 0..END_TO_END_ROUNDS {
            rates[0].push(backend_rate(&local, &domain, teams_usize, 1, slice)?);
            rates[1].push(backend_rate(&local, &domain, teams_usize, 2, slice)?);
            for (k, (processes, pool)) in pools.iter().enumerate() {
                let before = pool.stats();
                let cpu_before = process_cpu();
                let wall = Instant::now();
                // As many clients per process as `stepstone run` has trial threads.
                let clients = crate::ipc::SESSIONS_PER_PROCESS * processes;
                rates[LOCAL_MODES + k].push(backend_rate(pool, &domain, teams_usize, clients, slice)?);
                let elapsed = wall.elapsed().as_secs_f64();
                // Saturating: a failed `getrusage` reads as zero.
                let cpu = process_cpu().saturating_sub(cpu_before).as_secs_f64();
                let after = pool.stats();
                let transport_ns = (after.send_ns - before.send_ns) + (after.receive_ns - before.receive_ns);
                // Over the evaluators' time, not the clients': there are several clients per
                // evaluator, and the waiting ones would dilute the share.
                let evaluation_s = elapsed * *processes as f64;
                shares[k].push(transport_ns as f64 / 1e9 / evaluation_s);
                writes[k].push((after.write_ns - before.write_ns) as f64 / 1e9 / evaluation_s);
                learner_cpu[k].push(cpu / evaluation_s);
            }
        }
        let base = median(rates[0].clone());
        rows.push(EndToEnd {
            mode: "in-process, 1 thread".into(),
            teams_per_batch: teams,
            rate: base,
            speedup: 1.0,
            vs_one_process: None,
            transport_share: None,
            write_share: None,
            learner_cpu_share: None,
        });
        rows.push(EndToEnd {
            mode: "in-process, 2 threads".into(),
            teams_per_batch: teams,
            rate: median(rates[1].clone()),
            speedup: paired_ratio(&rates[1], &rates[0]),
            vs_one_process: None,
            transport_share: None,
            write_share: None,
            learner_cpu_share: None,
        });
        for (k, (processes, _)) in pools.iter().enumerate() {
            let rate = median(rates[LOCAL_MODES + k].clone());
            rows.push(EndToEnd {
                mode: format!("{processes} evaluator process{}", if *processes == 1 { "" } else { "es" }),
                teams_per_batch: teams,
                rate,
                speedup: paired_ratio(&rates[LOCAL_MODES + k], &rates[0]),
                vs_one_process: Some(paired_ratio(&rates[LOCAL_MODES + k], &rates[LOCAL_MODES])),
                transport_share: Some(median(shares[k].clone())),
                write_share: Some(median(writes[k].clone())),
                learner_cpu_share: Some(median(learner_cpu[k].clone())),
            });
        }
    }
    Ok(rows)
}

/// Team evaluations per second through the Rust client against a running `stepstone serve`,
/// one request of `teams` teams at a time.
pub fn client_rate(service: &str, teams: usize, budget: Duration) -> Result<f64, String> {
    let mut client = crate::client::Client::connect(service).map_err(|e| format!("{e:#}"))?;
    let domain = Setting::standard().domain().map_err(|e| e.to_string())?;
    if (client.agents, client.weights_per_agent) != (domain.n_rovers(), domain.n_weights()) {
        return Err("the server does not serve the standard setting".into());
    }
    let weights = random_weights(&domain, teams, 3);
    let mut out = Vec::new();
    client.evaluate(&weights, RewardKind::Dpp, &mut out).map_err(|e| format!("{e:#}"))?;
    let start = Instant::now();
    let mut done = 0;
    while start.elapsed() < budget {
        client.evaluate(&weights, RewardKind::Dpp, &mut out).map_err(|e| format!("{e:#}"))?;
        done += teams;
    }
    Ok(done as f64 / start.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ratio is taken round by round: a load that halves one mode's rate in a round halves the
    /// other's in the same round and leaves the ratio, where the medians' ratio would move.
    #[test]
    fn ratios_are_medians_of_each_rounds_ratio() {
        let (a, b) = ([2.0, 6.0, 30.0], [1.0, 2.0, 15.0]);
        assert_eq!(paired_ratio(&a, &b), 2.0);
        assert_eq!(median(a.to_vec()) / median(b.to_vec()), 3.0);
        assert_eq!(paired_ratio(&[4.0, 1.0, 9.0, 3.0], &[2.0, 1.0, 3.0, 1.0]), 2.5);
    }
}
