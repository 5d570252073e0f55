//! `stepstone bench`: fast path against the reference, in one run.

use std::time::Duration;

use stepstone_shared::RewardKind;

use crate::bench::{self, Setting};
use crate::cli::BenchArgs;
use crate::failure::Failure;
use crate::output::print_line;

pub fn run(args: &BenchArgs) -> Result<(), Failure> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        return Err(Failure::input("--seconds: must be a number > 0"));
    }
    let kernel = super::kernel_arg(args.kernel.as_deref())?;
    let setting = Setting {
        rovers: args.rovers,
        // The standard setting has 10 POIs for 12 rovers; other sizes scale alike.
        pois: args.pois.unwrap_or(((args.rovers as f64) * 10.0 / 12.0).round().max(1.0) as u32),
        coupling: args.coupling,
        teams: args.teams,
        kernel: kernel.name().to_string(),
        ..Setting::standard()
    };
    let domain = setting.domain().map_err(|e| Failure::input(e.to_string()))?;
    if args.teams == 0 {
        return Err(Failure::input("--teams: must be at least 1"));
    }
    if args.sizes.is_empty() || args.sizes.contains(&0) {
        return Err(Failure::input("--sizes: every batch size must be at least 1"));
    }
    super::check_domain(&domain, "--rovers, --pois", kernel, 1, false)?;
    super::check_batch(&domain, args.teams as usize, "--teams")?;
    if args.end_to_end || args.client.is_some() {
        let standard = Setting::standard().domain().map_err(|e| Failure::input(e.to_string()))?;
        let largest = args.sizes.iter().copied().max().unwrap_or(1) as usize;
        super::check_batch(&standard, largest, "--sizes")?;
    }
    if let Some(service) = &args.client {
        let mut lines = vec![format!("Rust client against `{service}`, D++, standard setting")];
        for &teams in &args.sizes {
            let rate = bench::client_rate(service, teams as usize, Duration::from_secs_f64(args.seconds))
                .map_err(Failure::Runtime)?;
            lines.push(format!("{teams:>6} teams per request: {rate:>10.0} teams/s"));
        }
        return print_line(&lines.join("\n"));
    }
    if args.end_to_end {
        let rows =
            bench::end_to_end(&args.sizes, Duration::from_secs_f64(args.seconds), kernel).map_err(Failure::Runtime)?;
        if args.json {
            return print_line(&serde_json::to_string(&rows).map_err(|e| Failure::runtime(e.to_string()))?);
        }
        let mut lines = vec![format!(
            "end to end, D++, standard setting, kernel {}; {}",
            kernel.name(),
            crate::results::cpu_model()
        )];
        lines.push(format!(
            "{:26} {:>6} {:>14} {:>14} {:>9} {:>10} {:>8} {:>12}",
            "mode", "teams", "teams/s", "vs in-process", "vs 1 proc", "transport", "writing", "learner CPU"
        ));
        let percent = |share: Option<f64>| share.map_or("-".to_string(), |s| format!("{:.2}%", 100.0 * s));
        for r in &rows {
            let vs_one = r.vs_one_process.map_or("-".to_string(), |v| format!("{v:.2}x"));
            lines.push(format!(
                "{:26} {:>6} {:>14.0} {:>13.2}x {:>9} {:>10} {:>8} {:>12}",
                r.mode,
                r.teams_per_batch,
                r.rate,
                r.speedup,
                vs_one,
                percent(r.transport_share),
                percent(r.write_share),
                percent(r.learner_cpu_share)
            ));
        }
        lines.extend(
            [
                "in-process, 2 threads: two independent sessions, what the two cores give now (the most 2 processes \
                 can reach)",
                "transport: loaning, sending and announcing batches, taking results in; writing: the teams' weights \
                 written into the samples; learner CPU: all the learner process's CPU time (both of those, blocking \
                 waits, wake-ups); each over the evaluators' time (wall x processes)",
            ]
            .map(String::from),
        );
        return print_line(&lines.join("\n"));
    }
    let report =
        bench::run(&setting, Duration::from_secs_f64(args.seconds), !args.no_reference).map_err(Failure::Runtime)?;
    if args.json {
        return print_line(&serde_json::to_string(&report).map_err(|e| Failure::runtime(e.to_string()))?);
    }
    let s = &report.setting;
    let mut lines = vec![
        format!(
            "setting: {} rovers, {} POIs, coupling {}, {} steps, {} hidden, batches of {} teams; kernel {}; {}",
            s.rovers, s.pois, s.coupling, s.steps, s.hidden, s.teams, s.kernel, s.cpu
        ),
        format!("{:6} {:>16} {:>16} {:>10} {:>12}", "reward", "fast teams/s", "reference/s", "ratio", "us/team"),
    ];
    for kind in RewardKind::ALL {
        let (f, r) = (report.fast.get(kind), report.reference.get(kind));
        lines.push(format!("{:6} {:>16.0} {:>16.0} {:>9.1}x {:>12.2}", kind.name(), f, r, f / r, 1e6 / f));
    }
    print_line(&lines.join("\n"))
}
