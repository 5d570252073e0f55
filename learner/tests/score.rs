//! `stepstone score` end to end, through the binary.

use std::io::Write;
use std::process::{Command, Stdio};

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde_json::{Value, json};
use stepstone_evaluator::reference::{self, Poi};
use stepstone_shared::RewardParams;

fn score(input: &str) -> (i32, String, String) {
    stepstone_with_input(&["score"], input)
}

/// `stepstone ARGS` with `input` on standard input: exit code, stdout, stderr.
fn stepstone_with_input(args: &[&str], input: &str) -> (i32, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_stepstone"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    (out.status.code().unwrap(), String::from_utf8(out.stdout).unwrap(), String::from_utf8(out.stderr).unwrap())
}

#[test]
fn toy_case_end_to_end() {
    let (code, out, err) =
        score(r#"{"pois": [[0, 0, 6]], "trajectory": [[[2, 0], [50, 50], [60, 50], [70, 50]]], "coupling": 3}"#);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["G"], json!(0.0));
    assert_eq!(v["rewards"][0], json!({"D": 0.0, "Dpp": 1.5, "c": 2, "g_calls": 5}));
    assert_eq!(v["rewards"].as_array().unwrap().len(), 4);
}

#[test]
fn file_argument_and_options() {
    let dir = std::env::temp_dir().join(format!("stepstone-score-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("case.json");
    std::fs::write(
        &path,
        r#"{"pois": [[0, 0, 8]], "trajectory": [[[1, 0], [0, 3], [0, 2]]], "requirements": [1, 1],
            "rover_types": [0, 1, 0], "distance_aggregation": "sum", "time_aggregation": "final",
            "include_initial": false, "observation_radius": 5.0, "min_distance": 0.5}"#,
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_stepstone")).arg("score").arg(&path).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    // Sum aggregation: 8 / (1 + 3).
    assert_eq!(v["G"], json!(2.0));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn team_too_small_scores_zero() {
    let (code, out, _) = score(r#"{"pois": [[0, 0, 6]], "trajectory": [[[1, 0], [0, 1]]], "coupling": 5}"#);
    assert_eq!(code, 0);
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["G"], json!(0.0));
}

#[test]
fn bad_input_is_one_line_naming_the_field_with_exit_code_2() {
    let base = r#""pois": [[0, 0, 6]], "trajectory": [[[2, 0], [5, 5]]]"#;
    let cases = [
        ("not json".to_string(), "not valid JSON"),
        (r#"{"trajectory": [[[2, 0]]], "coupling": 3}"#.to_string(), "pois"),
        (format!("{{{base}, \"coupling\": 3, \"cupling\": 2}}"), "cupling"),
        (
            r#"{"pois": [[0, 0, 6]], "trajectory": [[[2, 0], [5, 5]], [[1, 1]]], "coupling": 3}"#.to_string(),
            "trajectory[1]",
        ),
        (
            r#"{"pois": [[0, 0, 6]], "trajectory": [[[2, 0], [5, 1e999]]], "coupling": 3}"#.to_string(),
            "trajectory[0][1]",
        ),
        (r#"{"pois": [[0, 0, NaN]], "trajectory": [[[2, 0]]], "coupling": 3}"#.to_string(), "not valid JSON"),
        (r#"{"pois": [[0, 0, 1e300]], "trajectory": [[[2, 0]]], "coupling": 3}"#.to_string(), "pois[0]"),
        (format!("{{{base}, \"coupling\": 3, \"observation_radius\": -1}}"), "observation_radius"),
        (format!("{{{base}, \"coupling\": 0}}"), "coupling"),
        (format!("{{{base}}}"), "coupling"),
        (format!("{{{base}, \"coupling\": 3, \"requirements\": [3]}}"), "coupling"),
        (format!("{{{base}, \"requirements\": [1, 1], \"rover_types\": [0, 2]}}"), "rover_types[1]"),
        (format!("{{{base}, \"requirements\": [1, 1], \"rover_types\": [0]}}"), "rover_types"),
        (format!("{{{base}, \"requirements\": [1, 1]}}"), "rover_types"),
        (format!("{{{base}, \"coupling\": 3, \"time_aggregation\": \"mean\"}}"), "time_aggregation"),
        (format!("{{{base}, \"coupling\": -3}}"), "coupling"),
        (r#"{"pois": [[0, 6]], "trajectory": [[[2, 0]]], "coupling": 3}"#.to_string(), "pois[0]"),
        (r#"{"pois": [], "trajectory": [[[2, 0]]], "coupling": 3}"#.to_string(), "pois"),
        (r#"{"pois": [[0, 0, 1]], "trajectory": [], "coupling": 3}"#.to_string(), "trajectory"),
    ];
    for (input, field) in cases {
        let (code, out, err) = score(&input);
        assert_eq!(code, 2, "{input}: {err}");
        assert!(out.is_empty(), "{input}: printed {out}");
        assert_eq!(err.lines().count(), 1, "{input}: {err}");
        assert!(err.contains(field), "{input}: `{err}` does not name `{field}`");
        assert!(!err.contains("panicked"), "{input}: {err}");
    }
}

/// Random cases scored by the binary agree with the reference computed here.
#[test]
fn score_agrees_with_the_reference_from_outside() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(42);
    for _ in 0..40 {
        let n = rng.random_range(1..8usize);
        let n_states = rng.random_range(1..5usize);
        let coupling = rng.random_range(1..4u32);
        let pois: Vec<[f64; 3]> = (0..rng.random_range(1..5))
            .map(|_| [rng.random_range(0..10) as f64, rng.random_range(0..10) as f64, rng.random_range(1..=10) as f64])
            .collect();
        let states: Vec<Vec<[f64; 2]>> = (0..n_states)
            .map(|_| {
                (0..n).map(|_| [rng.random_range(0.0..10.0f32) as f64, rng.random_range(0.0..10.0f32) as f64]).collect()
            })
            .collect();
        let input = json!({"pois": pois, "trajectory": states, "coupling": coupling}).to_string();
        let (code, out, err) = score(&input);
        assert_eq!(code, 0, "{err}");
        let v: Value = serde_json::from_str(&out).unwrap();
        let ref_pois: Vec<Poi> = pois.iter().map(|p| Poi { x: p[0], y: p[1], value: p[2] }).collect();
        let params = RewardParams::with_coupling(coupling);
        for i in 0..n {
            let r = reference::rewards(&ref_pois, &states, &vec![0; n], &params, i);
            let got = &v["rewards"][i];
            let scale = r.g.abs().max(1.0);
            assert!((v["G"].as_f64().unwrap() - r.g).abs() <= 1e-5 * scale);
            assert!((got["D"].as_f64().unwrap() - r.d).abs() <= 1e-5 * scale, "{input}");
            assert!((got["Dpp"].as_f64().unwrap() - r.dpp).abs() <= 1e-5 * scale, "{input}");
            assert_eq!(got["c"].as_u64().unwrap(), r.c as u64, "{input}");
        }
    }
}

fn score_lines(input: &str) -> (i32, String, String) {
    stepstone_with_input(&["score", "--lines"], input)
}

/// Random cases of one and of several types, in one stream: each line's answer is, byte for
/// byte, what `stepstone score` prints for that case alone (one reward engine reused from
/// case to case changes nothing).
#[test]
fn lines_answer_each_case_as_a_case_alone() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    let mut cases = Vec::new();
    for k in 0..30 {
        let n = rng.random_range(1..7usize);
        let pois: Vec<[f64; 3]> = (0..rng.random_range(1..5))
            .map(|_| [rng.random_range(0..8) as f64, rng.random_range(0..8) as f64, rng.random_range(1..=10) as f64])
            .collect();
        let states: Vec<Vec<[f64; 2]>> = (0..rng.random_range(1..5))
            .map(|_| {
                (0..n).map(|_| [rng.random_range(0.0..8.0f32) as f64, rng.random_range(0.0..8.0f32) as f64]).collect()
            })
            .collect();
        let case = if k % 3 == 2 {
            let types: Vec<u32> = (0..n).map(|j| (j % 2) as u32).collect();
            json!({"pois": pois, "trajectory": states, "requirements": [1, 1], "rover_types": types})
        } else {
            json!({"pois": pois, "trajectory": states, "coupling": rng.random_range(1..4u32)})
        };
        cases.push(case.to_string());
    }
    let (code, out, err) = score_lines(&(cases.join("\n") + "\n"));
    assert_eq!(code, 0, "{err}");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), cases.len());
    for (case, line) in cases.iter().zip(&lines) {
        let (code, alone, err) = score(case);
        assert_eq!(code, 0, "{err}");
        assert_eq!(alone.trim_end(), *line, "{case}");
    }
}

/// A bad line is answered in its place, naming its line and field; the lines after it are
/// still scored; blank lines are skipped; the exit is 2 with one line on standard error.
#[test]
fn lines_answer_a_bad_line_in_place_and_go_on() {
    let good = r#"{"pois": [[0, 0, 6]], "trajectory": [[[2, 0], [50, 50], [60, 50], [70, 50]]], "coupling": 3}"#;
    let input =
        format!("{good}\n\n{{\"pois\": [[0, 6]], \"trajectory\": [[[2, 0]]], \"coupling\": 3}}\nnot json\n{good}");
    let (code, out, err) = score_lines(&input);
    assert_eq!(code, 2, "{err}");
    let lines: Vec<Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 4, "{out}");
    assert_eq!(lines[0]["rewards"][0], json!({"D": 0.0, "Dpp": 1.5, "c": 2, "g_calls": 5}));
    assert_eq!(lines[1]["line"], json!(3));
    assert!(lines[1]["error"].as_str().unwrap().contains("pois[0]"), "{}", lines[1]);
    assert_eq!(lines[2]["line"], json!(4));
    assert!(lines[2]["error"].as_str().unwrap().contains("not valid JSON"), "{}", lines[2]);
    assert_eq!(lines[3], lines[0]);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("2 of 4 cases") && err.contains("line 3"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// Through pipes, one case at a time: each answer arrives before the next case is written
/// (no waiting for the end of the input), as a program that drives it needs.
#[test]
fn lines_answer_before_the_next_line_is_written() {
    use std::io::{BufRead, BufReader};
    let mut child = Command::new(env!("CARGO_BIN_EXE_stepstone"))
        .args(["score", "--lines", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    for k in 1..=5 {
        writeln!(stdin, r#"{{"pois": [[0, 0, {k}]], "trajectory": [[[1, 0], [0, 1]]], "coupling": 2}}"#).unwrap();
        stdin.flush().unwrap();
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        let v: Value = serde_json::from_str(&line).unwrap();
        // Two observers at distance 1 of a POI worth k: G = k / 1.
        assert_eq!(v["G"], json!(k as f64), "{line}");
    }
    drop(stdin);
    assert!(child.wait().unwrap().success());
}
