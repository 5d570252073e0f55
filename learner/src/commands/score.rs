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
    let traj = Trajectory::from_states(&case.states);
    let pois = PoiView { x: &case.poi_x, y: &case.poi_y, value: &case.poi_value };
    let mut out = vec![AgentOutcome::default(); traj.n_rovers];
    let g = RewardEngine::new().score(pois, &traj, &case.rover_types, &case.params, RewardKind::Dpp, &mut out);
    ScoreOutput {
        g,
        rewards: out.iter().map(|a| AgentScore { d: a.d, dpp: a.dpp, c: a.c, g_calls: a.g_calls }).collect(),
    }
}
