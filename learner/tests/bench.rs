//! The bench command's output shapes (its numbers are measurements, never asserted here).

use std::process::Command;

fn stepstone(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_stepstone")).args(args).output().unwrap()
}

fn json(args: &[&str]) -> serde_json::Value {
    let out = stepstone(args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON value")
}

#[test]
fn bench_json_is_one_object_with_fast_and_reference_rates() {
    let report = json(&["bench", "--json", "--seconds", "0.05"]);
    assert_eq!(report["setting"]["rovers"], 12);
    assert_eq!(report["setting"]["teams"], 30);
    for side in ["fast", "reference"] {
        for kind in ["G", "D", "Dpp"] {
            let rate = report[side][kind].as_f64().unwrap_or_else(|| panic!("{side}.{kind} missing"));
            assert!(rate > 0.0, "{side}.{kind} = {rate}");
        }
    }
}

#[test]
fn end_to_end_json_has_every_mode_at_both_batch_sizes() {
    // Small batches: the test build is not the release build.
    let rows = json(&["bench", "--end-to-end", "--json", "--seconds", "0.5", "--sizes", "30,48"]);
    let rows = rows.as_array().expect("an array of measurements");
    let modes: Vec<(String, u64)> = rows
        .iter()
        .map(|r| (r["mode"].as_str().unwrap().to_string(), r["teams_per_batch"].as_u64().unwrap()))
        .collect();
    let expected: Vec<(String, u64)> = [30u64, 48]
        .into_iter()
        .flat_map(|teams| {
            ["in-process, 1 thread", "in-process, 2 threads", "1 evaluator process", "2 evaluator processes"]
                .map(|m| (m.to_string(), teams))
        })
        .collect();
    assert_eq!(modes, expected);
    for r in rows {
        assert!(r["rate"].as_f64().unwrap() > 0.0, "{r}");
        let pool = r["mode"].as_str().unwrap().contains("evaluator");
        assert_eq!(r["transport_share"].is_number(), pool, "{r}");
        assert_eq!(r["write_share"].is_number(), pool, "{r}");
        assert_eq!(r["learner_cpu_share"].is_number(), pool, "{r}");
        for share in ["transport_share", "write_share"] {
            // A share of the evaluators' time: more than nothing, less than all of it.
            if let Some(s) = r[share].as_f64() {
                assert!(s > 0.0 && s < 1.0, "{share}: {r}");
            }
        }
        if let Some(cpu) = r["learner_cpu_share"].as_f64() {
            // The learner's threads do the timed writing and transport, and more. The timers
            // read wall time, which a preempted thread keeps counting and its CPU time does
            // not: hence only half of it on a shared machine. (The test build is unoptimised
            // and the machine shared: no upper bound.)
            let timed = r["transport_share"].as_f64().unwrap() + r["write_share"].as_f64().unwrap();
            assert!(cpu > 0.0, "{r}");
            assert!(cpu >= 0.5 * timed, "{r}");
        }
        assert_eq!(r["vs_one_process"].is_number(), pool, "{r}");
        if r["mode"] == "in-process, 1 thread" {
            assert_eq!(r["speedup"].as_f64(), Some(1.0));
        }
        if r["mode"] == "1 evaluator process" {
            assert_eq!(r["vs_one_process"].as_f64(), Some(1.0));
        }
    }
}

#[test]
fn bench_rejects_a_bad_duration() {
    for seconds in ["0", "-1", "nan"] {
        let out = stepstone(&["bench", &format!("--seconds={seconds}")]);
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("--seconds"), "{}", String::from_utf8_lossy(&out.stderr));
    }
    // Bad, or more than the memory holds (4e9 teams: 19 TB of weights): exit 2, naming the option.
    for (args, option) in [
        (&["--end-to-end", "--sizes", "30,0"][..], "--sizes"),
        (&["--end-to-end", "--sizes", "30,4000000000"][..], "--sizes"),
        (&["--teams", "4000000000"][..], "--teams"),
        // 65536 rovers: an evaluator's buffers alone would be 256 GiB.
        (&["--rovers", "65536"][..], "--rovers, --pois: 65536 rovers"),
    ] {
        let out = stepstone(&[&["bench"][..], args].concat());
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(String::from_utf8_lossy(&out.stderr).contains(option), "{}", String::from_utf8_lossy(&out.stderr));
    }
}
