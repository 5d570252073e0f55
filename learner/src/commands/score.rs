//! `stepstone score`: one JSON case in, one JSON result out.

use std::io::Read;

use serde::Serialize;
use stepstone_evaluator::{PoiView, RewardEngine, Trajectory};
use stepstone_shared::score::{ScoreCase, ValidCase};
use stepstone_shared::{AgentOutcome, RewardKind};

use crate::cli::ScoreArgs;
use crate::failure::Failure;

#[derive(Debug, Serialize)]
pub struct ScoreOutput {
    #[serde(rename = "G")]
    pub g: f32,
    pub rewards: Vec<AgentScore>,
}

#[derive(Debug, Serialize)]
pub struct AgentScore {
    #[serde(rename = "D")]
    pub d: f32,
    #[serde(rename = "Dpp")]
    pub dpp: f32,
    pub c: u32,
    pub g_calls: u32,
}

pub fn run(args: &ScoreArgs) -> Result<(), Failure> {
    if args.lines {
        return run_lines(args);
    }
    let text = match args.file.as_deref() {
        None => read_stdin()?,
        Some(path) if path.as_os_str() == "-" => read_stdin()?,
        Some(path) => std::fs::read_to_string(path)
            .map_err(|e| Failure::input(format!("{}: cannot read: {e}", path.display())))?,
    };
    let case = parse(&text)?;
    let output = score(&case);
    let json = serde_json::to_string(&output).map_err(|e| Failure::runtime(format!("cannot encode result: {e}")))?;
    crate::output::print_line(&json)
}

/// A line of `--lines` input that is not a valid case: what its output line says.
#[derive(Debug, Serialize)]
struct LineError {
    line: usize,
    error: String,
}

/// `--lines`: each non-blank line a case, each answered on its own output line, flushed before
/// the next line is read, so a program can write a case and read its result through pipes.
/// A bad line is answered with a [`LineError`] and the rest go on; the exit is then 2, with a
/// line on standard error naming how many failed and the first. A reader that closes its end
/// stops the scoring, with no error.
fn run_lines(args: &ScoreArgs) -> Result<(), Failure> {
    use std::io::{BufRead, Write};
    let (name, mut input): (String, Box<dyn BufRead>) = match args.file.as_deref() {
        Some(path) if path.as_os_str() != "-" => {
            let file = std::fs::File::open(path)
                .map_err(|e| Failure::input(format!("{}: cannot read: {e}", path.display())))?;
            (path.display().to_string(), Box::new(std::io::BufReader::new(file)))
        }
        _ => ("standard input".to_string(), Box::new(std::io::stdin().lock())),
    };
    let mut engine = RewardEngine::new();
    let mut stdout = std::io::stdout().lock();
    let (mut cases, mut failed, mut first_failed) = (0usize, 0usize, None);
    let mut bytes = Vec::new();
    for number in 1.. {
        bytes.clear();
        if input.read_until(b'\n', &mut bytes).map_err(|e| Failure::input(format!("{name}: line {number}: {e}")))? == 0
        {
            break;
        }
        // Not UTF-8 is one bad line, answered as the others are.
        let text = String::from_utf8_lossy(&bytes);
        if text.trim().is_empty() {
            continue;
        }
        cases += 1;
        let answer = match parse(&text) {
            Ok(case) => serde_json::to_string(&score_with(&mut engine, &case)),
            Err(e) => {
                failed += 1;
                first_failed.get_or_insert(number);
                serde_json::to_string(&LineError { line: number, error: e.to_string() })
            }
        }
        .map_err(|e| Failure::runtime(format!("cannot encode result: {e}")))?;
        match writeln!(stdout, "{answer}").and_then(|()| stdout.flush()) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
            Err(e) => return Err(Failure::runtime(format!("standard output: {e}"))),
        }
    }
    match first_failed {
        None => Ok(()),
        Some(line) => {
            Err(Failure::input(format!("{name}: {failed} of {cases} cases are not valid (the first on line {line})")))
        }
    }
}

fn read_stdin() -> Result<String, Failure> {
    let mut text = String::new();
    std::io::stdin().read_to_string(&mut text).map_err(|e| Failure::input(format!("standard input: {e}")))?;
    Ok(text)
}

/// Parses and validates a case; the error names the offending field.
pub fn parse(text: &str) -> Result<ValidCase, Failure> {
    let mut de = serde_json::Deserializer::from_str(text);
    let case: ScoreCase = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let at = if path == "." || path.is_empty() { "case".to_string() } else { path };
        if inner.is_syntax() || inner.is_eof() {
            Failure::input(format!("{at}: not valid JSON: {inner}"))
        } else {
            Failure::input(format!("{at}: {inner}"))
        }
    })?;
    de.end().map_err(|e| Failure::input(format!("case: not valid JSON: {e}")))?;
    case.validate().map_err(|e| Failure::input(e.to_string()))
}

/// Scores a valid case with the fast reward path.
pub fn score(case: &ValidCase) -> ScoreOutput {
    score_with(&mut RewardEngine::new(), case)
}

/// [`score`] in `engine`'s buffers (reused from case to case).
pub fn score_with(engine: &mut RewardEngine, case: &ValidCase) -> ScoreOutput {
    let traj = Trajectory::from_states(&case.states);
    let pois = PoiView { x: &case.poi_x, y: &case.poi_y, value: &case.poi_value };
    let mut out = vec![AgentOutcome::default(); traj.n_rovers];
    let g = engine.score(pois, &traj, &case.rover_types, &case.params, RewardKind::Dpp, &mut out);
    ScoreOutput {
        g,
        rewards: out.iter().map(|a| AgentScore { d: a.d, dpp: a.dpp, c: a.c, g_calls: a.g_calls }).collect(),
    }
}
