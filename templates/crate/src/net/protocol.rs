//! The request/response protocol of the TCP server (OpEn-compatible; see docs/protocol.md).
//!
//! Parsing and serialising only; requests are executed by a [`Session`] (the transport,
//! [`crate::net::server`], holds it).
//!
//! * [`parse_request`] turns one framed message into a [`Request`], validating the *whole*
//!   request (JSON, token, kind, field types, lengths, values) before anything is executed.
//! * [`RunRequest::start`] is how a `Run` starts a [`Session::solve_next`];
//!   [`encode_run_result`] writes its answer (solution or error).
//! * `encode_*` write the other responses. Responses are compact JSON without the trailing
//!   newline (the transport adds it).
//!
//! Error codes are [`ErrorCode`]s (the crate's one table).

use crate::dims;
use crate::net::json::{self, ObjectWriter, Value};
use crate::session::{GuessSource, NextStart, Session, Step};
use crate::{ErrorCode, Report, SolverError};

/// Fields allowed inside `Run`.
const RUN_FIELDS: &str = "parameter, initial_guess, initial_lagrange_multipliers, \
     initial_penalty, cold_start, omit_multipliers";

/// Largest magnitude accepted for the integer of `Ping`/`Kill` (exact in an f64).
const MAX_SAFE_INTEGER: f64 = 9_007_199_254_740_992.0;

/// A request rejected before execution: an error code and a message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProtocolError {
    /// The error code (an [`ErrorCode`]'s number).
    pub code: i32,
    /// Human-readable message naming the field and the sizes involved.
    pub message: String,
}

impl ProtocolError {
    fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ProtocolError {
            code: code.code(),
            message: message.into(),
        }
    }

    fn invalid(message: impl Into<String>) -> Self {
        ProtocolError::new(ErrorCode::InvalidArgument, message)
    }
}

/// A validated `Run` request. Reused across requests of a connection (buffers keep capacity).
#[derive(Debug, Default, Clone)]
pub struct RunRequest {
    parameter: Vec<f64>,
    initial_guess: Vec<f64>,
    has_initial_guess: bool,
    multipliers: Vec<f64>,
    has_multipliers: bool,
    initial_penalty: Option<f64>,
    cold_start: bool,
    omit_multipliers: bool,
}

impl RunRequest {
    /// The parameter p (length `dims::NP`).
    pub fn parameter(&self) -> &[f64] {
        &self.parameter
    }

    /// The client's initial guess (length `dims::NZ`), if given.
    pub fn initial_guess(&self) -> Option<&[f64]> {
        self.has_initial_guess.then_some(&self.initial_guess[..])
    }

    /// The client's initial Lagrange multipliers (length `dims::NF`), if given.
    pub fn initial_lagrange_multipliers(&self) -> Option<&[f64]> {
        self.has_multipliers.then_some(&self.multipliers[..])
    }

    /// The initial penalty (finite, > 0), if given.
    pub fn initial_penalty(&self) -> Option<f64> {
        self.initial_penalty
    }

    /// Whether the client asked for a cold start (ignore the server's warm start).
    pub fn cold_start(&self) -> bool {
        self.cold_start
    }

    /// Whether the answer leaves out the multipliers (`"lagrange_multipliers": []`): at
    /// scale they are most of the answer's bytes (NF numbers) and a client that lets the
    /// server carry them (its warm start) does not read them.
    pub fn omit_multipliers(&self) -> bool {
        self.omit_multipliers
    }

    /// The start of the session's next solve this request asks for.
    pub fn start(&self) -> NextStart<'_> {
        NextStart {
            initial_guess: self.initial_guess(),
            initial_multipliers: self.initial_lagrange_multipliers(),
            initial_penalty: self.initial_penalty,
            cold_start: self.cold_start,
        }
    }

    fn reset(&mut self) {
        self.parameter.clear();
        self.initial_guess.clear();
        self.has_initial_guess = false;
        self.multipliers.clear();
        self.has_multipliers = false;
        self.initial_penalty = None;
        self.cold_start = false;
        self.omit_multipliers = false;
    }
}

/// A parsed, validated request.
#[derive(Debug, Clone, Copy)]
pub enum Request<'a> {
    /// Solve; the data lives in the `RunRequest` passed to [`parse_request`].
    Run(&'a RunRequest),
    /// `{"Ping": n}`: answer `{"Pong": n}`.
    Ping(i64),
    /// `{"Kill": n}`: answer `{"Killed": n}`, then shut the server down.
    Kill(i64),
}

/// Parses and validates one request. `token` is the configured token (None: no token
/// required, a `token` field is ignored). `run` is reused storage for a `Run` request.
pub fn parse_request<'a>(
    bytes: &[u8],
    token: Option<&str>,
    run: &'a mut RunRequest,
) -> Result<Request<'a>, ProtocolError> {
    let value = json::parse(bytes)
        .map_err(|e| ProtocolError::invalid(format!("invalid request: malformed JSON: {e}")))?;
    let members = value.as_object().ok_or_else(|| {
        ProtocolError::invalid(format!(
            "invalid request: expected a JSON object such as {{\"Run\": {{...}}}}, found {}",
            value.type_name()
        ))
    })?;
    if let Some(expected) = token {
        check_token(value.get("token"), expected)?;
    }
    let (kind, payload) = request_kind(members)?;
    match kind {
        "Run" => {
            parse_run(payload, run)?;
            Ok(Request::Run(run))
        }
        "Ping" => Ok(Request::Ping(integer_payload("Ping", payload)?)),
        "Kill" => Ok(Request::Kill(integer_payload("Kill", payload)?)),
        other => Err(ProtocolError::invalid(format!(
            "invalid request: unknown request kind {other:?} (expected \"Run\", \"Ping\" or \"Kill\")"
        ))),
    }
}

/// Compares the request's `token` with the configured one in constant time.
fn check_token(given: Option<&Value>, expected: &str) -> Result<(), ProtocolError> {
    let ok = given
        .and_then(Value::as_str)
        .is_some_and(|t| constant_time_eq(t.as_bytes(), expected.as_bytes()));
    if ok {
        Ok(())
    } else {
        Err(ProtocolError::new(
            ErrorCode::Unauthorized,
            "unauthorized: missing or wrong \"token\"",
        ))
    }
}

/// Equality whose running time depends only on the length of `expected`.
pub fn constant_time_eq(given: &[u8], expected: &[u8]) -> bool {
    let mut diff = given.len() ^ expected.len();
    for (i, &e) in expected.iter().enumerate() {
        let g = given.get(i).copied().unwrap_or(!e);
        diff |= usize::from(g ^ e);
    }
    std::hint::black_box(diff) == 0
}

/// The single request kind member (`token` is not a kind).
fn request_kind(members: &[(String, Value)]) -> Result<(&str, &Value), ProtocolError> {
    let mut kinds = members.iter().filter(|(k, _)| k != "token");
    let (kind, payload) = kinds.next().ok_or_else(|| {
        ProtocolError::invalid(
            "invalid request: missing request kind (\"Run\", \"Ping\" or \"Kill\")",
        )
    })?;
    if let Some((second, _)) = kinds.next() {
        return Err(ProtocolError::invalid(format!(
            "invalid request: more than one request kind ({kind:?} and {second:?})"
        )));
    }
    Ok((kind.as_str(), payload))
}

/// The integer of `{"Ping": n}` / `{"Kill": n}`.
fn integer_payload(kind: &str, payload: &Value) -> Result<i64, ProtocolError> {
    match payload.as_f64() {
        Some(x) if x.fract() == 0.0 && x.abs() <= MAX_SAFE_INTEGER => Ok(x as i64),
        _ => Err(ProtocolError::invalid(format!(
            "invalid request: {kind} expects an integer (|n| <= 2^53), found {}",
            describe(payload)
        ))),
    }
}

/// "a string", or "the number 1.5" for numbers (so the message says what was wrong).
fn describe(v: &Value) -> String {
    match v {
        Value::Number(x) => format!("the number {x}"),
        other => other.type_name().to_string(),
    }
}

/// Parses and validates the payload of `Run` into `run`.
fn parse_run(payload: &Value, run: &mut RunRequest) -> Result<(), ProtocolError> {
    run.reset();
    let members = payload.as_object().ok_or_else(|| {
        ProtocolError::invalid(format!(
            "invalid request: Run expects an object {{\"parameter\": [...], ...}}, found {}",
            payload.type_name()
        ))
    })?;
    let mut has_parameter = false;
    for (key, value) in members {
        match key.as_str() {
            "parameter" => {
                read_numbers("parameter", value, &mut run.parameter)?;
                has_parameter = true;
            }
            "initial_guess" => {
                run.has_initial_guess = read_optional_numbers(key, value, &mut run.initial_guess)?
            }
            "initial_lagrange_multipliers" => {
                run.has_multipliers = read_optional_numbers(key, value, &mut run.multipliers)?
            }
            "initial_penalty" => run.initial_penalty = read_penalty(value)?,
            "cold_start" => run.cold_start = read_optional_bool(key, value)?,
            "omit_multipliers" => run.omit_multipliers = read_optional_bool(key, value)?,
            other => {
                return Err(ProtocolError::invalid(format!(
                    "invalid request: unknown field {other:?} in Run (allowed: {RUN_FIELDS})"
                )))
            }
        }
    }
    if !has_parameter {
        return Err(ProtocolError::invalid(
            "invalid request: missing field \"parameter\" in Run",
        ));
    }
    if run.cold_start && run.has_initial_guess {
        return Err(ProtocolError::invalid(
            "invalid request: \"cold_start\": true contradicts a given \"initial_guess\"",
        ));
    }
    check_lengths(run)
}

/// The length checks, in OpEn's code order of precedence: parameter, guess, multipliers.
fn check_lengths(run: &RunRequest) -> Result<(), ProtocolError> {
    check_length(
        ErrorCode::Parameter,
        "parameter",
        run.parameter.len(),
        dims::NP,
    )?;
    if run.has_initial_guess {
        check_length(
            ErrorCode::InitialGuess,
            "initial_guess",
            run.initial_guess.len(),
            dims::NZ,
        )?;
    }
    if run.has_multipliers {
        check_length(
            ErrorCode::Multipliers,
            "initial_lagrange_multipliers",
            run.multipliers.len(),
            dims::NF,
        )?;
    }
    Ok(())
}

fn check_length(
    code: ErrorCode,
    field: &str,
    provided: usize,
    expected: usize,
) -> Result<(), ProtocolError> {
    if provided == expected {
        Ok(())
    } else {
        Err(ProtocolError::new(
            code,
            format!("wrong length of \"{field}\": provided {provided}, expected {expected}"),
        ))
    }
}

/// Reads an array of finite numbers into `out` (cleared first).
fn read_numbers(field: &str, value: &Value, out: &mut Vec<f64>) -> Result<(), ProtocolError> {
    let items = value.as_array().ok_or_else(|| {
        ProtocolError::invalid(format!(
            "invalid request: \"{field}\" must be an array of numbers, found {}",
            value.type_name()
        ))
    })?;
    out.clear();
    out.reserve(items.len());
    for (i, item) in items.iter().enumerate() {
        match item.as_f64() {
            Some(x) if x.is_finite() => out.push(x),
            _ => {
                return Err(ProtocolError::invalid(format!(
                    "invalid request: \"{field}\"[{i}] must be a finite number, found {}",
                    item.type_name()
                )))
            }
        }
    }
    Ok(())
}

/// Like [`read_numbers`], `null` meaning absent; returns whether an array was given.
fn read_optional_numbers(
    field: &str,
    value: &Value,
    out: &mut Vec<f64>,
) -> Result<bool, ProtocolError> {
    if value.is_null() {
        return Ok(false);
    }
    read_numbers(field, value, out)?;
    Ok(true)
}

/// `initial_penalty`: null or a finite number > 0.
fn read_penalty(value: &Value) -> Result<Option<f64>, ProtocolError> {
    match value {
        Value::Null => Ok(None),
        Value::Number(c) if c.is_finite() && *c > 0.0 => Ok(Some(*c)),
        other => Err(ProtocolError::invalid(format!(
            "invalid request: \"initial_penalty\" must be a finite number > 0 or null, found {}",
            describe(other)
        ))),
    }
}

/// A boolean field, `null` meaning false.
fn read_optional_bool(field: &str, value: &Value) -> Result<bool, ProtocolError> {
    match value {
        Value::Null => Ok(false),
        Value::Bool(b) => Ok(*b),
        other => Err(ProtocolError::invalid(format!(
            "invalid request: \"{field}\" must be a boolean or null, found {}",
            other.type_name()
        ))),
    }
}

/// Writes `{"type":"Error","code":c,"message":"..."}`.
pub fn encode_error(out: &mut String, code: i32, message: &str) {
    let mut w = ObjectWriter::new(out);
    w.str("type", "Error");
    w.i64("code", i64::from(code));
    w.str("message", message);
    w.finish();
}

/// Writes `{"Pong":n}`.
pub fn encode_pong(out: &mut String, n: i64) {
    let mut w = ObjectWriter::new(out);
    w.i64("Pong", n);
    w.finish();
}

/// Writes `{"Killed":n}` (the acknowledgement of `Kill`).
pub fn encode_killed(out: &mut String, n: i64) {
    let mut w = ObjectWriter::new(out);
    w.i64("Killed", n);
    w.finish();
}

/// Everything a successful solve reports.
pub struct SolveOutput<'a> {
    /// The solver's report.
    pub report: &'a Report,
    /// The solution z.
    pub solution: &'a [f64],
    /// The multipliers after the solve.
    pub multipliers: &'a [f64],
    /// Max violation per family: obstacle, separation, rate.
    pub violations: [f64; 3],
    /// Origin of the initial guess.
    pub source: GuessSource,
}

/// Writes the success response of `Run` (OpEn's fields, then ours). Fails on a non-finite
/// value, naming the field (the caller then answers error 2000 instead).
pub fn encode_solution(out: &mut String, s: &SolveOutput<'_>) -> Result<(), json::EncodeError> {
    let r = s.report;
    let mut w = ObjectWriter::new(out);
    w.str("exit_status", r.exit_status.as_str());
    w.usize("num_outer_iterations", r.num_outer_iterations);
    w.usize("num_inner_iterations", r.num_inner_iterations);
    w.f64("last_problem_norm_fpr", r.last_problem_norm_fpr)?;
    w.f64("delta_y_norm_over_c", r.delta_y_norm_over_c)?;
    w.f64("f2_norm", r.f2_norm)?;
    w.f64("f_inf_norm", r.f_inf_norm)?;
    w.f64("solve_time_ms", r.solve_time.as_secs_f64() * 1e3)?;
    w.f64("penalty", r.penalty)?;
    w.usize("num_unreachable", r.num_unreachable);
    w.usize("num_violated", r.num_violated);
    w.f64("max_depth", r.max_depth)?;
    w.usize("num_gradient_evaluations", r.num_grad_evaluations);
    w.usize("num_cost_evaluations", r.num_psi_evaluations);
    w.f64_array("solution", s.solution)?;
    w.f64_array("lagrange_multipliers", s.multipliers)?;
    w.f64("cost", r.cost)?;
    let [obstacle, separation, rate] = s.violations;
    let out = w.key("violations");
    let mut v = ObjectWriter::new(out);
    v.f64("obstacle", obstacle)?;
    v.f64("separation", separation)?;
    v.f64("rate", rate)?;
    v.finish();
    w.str("initial_guess_source", s.source.as_str());
    w.finish();
    Ok(())
}

impl<'a> SolveOutput<'a> {
    /// The output of `step`, the last successful solve of `session`; without the multipliers
    /// (an empty array) when `omit_multipliers`.
    pub fn new(session: &'a Session, step: &'a Step, omit_multipliers: bool) -> Self {
        let multipliers = session.solver().multipliers();
        SolveOutput {
            report: &step.report,
            solution: session.solution(),
            multipliers: if omit_multipliers { &[] } else { multipliers },
            violations: session.solver().family_violations(),
            source: step.source,
        }
    }
}

/// Writes the answer of a `Run` executed by `session`: the solution, or error 2000 (or the
/// solver error's code) with "problem solution failed: ..." (also when the solution cannot be
/// encoded because of a non-finite value; such a solve never becomes the warm start).
/// `omit_multipliers`: the request's [`RunRequest::omit_multipliers`].
pub fn encode_run_result(
    out: &mut String,
    session: &Session,
    result: &Result<Step, SolverError>,
    omit_multipliers: bool,
) {
    let step = match result {
        Ok(step) => step,
        Err(e) => {
            let msg = format!("problem solution failed: {e}");
            return encode_error(out, e.code(), &msg);
        }
    };
    let start = out.len();
    if let Err(e) = encode_solution(out, &SolveOutput::new(session, step, omit_multipliers)) {
        out.truncate(start);
        let msg = format!("problem solution failed: internal error: {e}");
        encode_error(out, ErrorCode::Solver.code(), &msg);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A plausible parameter: agents spread along y at 1 m height, hovering, reference =
    /// start, obstacles inactive, any later blocks zero. Valid for every generated problem.
    pub(crate) fn test_parameter() -> Vec<f64> {
        let (na, m) = (dims::NA, dims::M);
        let mut p = vec![0.0; dims::NP];
        for i in 0..na {
            let y = i as f64 - (na as f64 - 1.0) / 2.0;
            p[i * 8 + 1] = y;
            p[i * 8 + 2] = 1.0;
            p[na * 8 + i * 3] = 9.82;
            p[na * 11 + i * 8 + 1] = y;
            p[na * 11 + i * 8 + 2] = 1.0;
        }
        for s in 0..m {
            p[na * 19 + s * 5] = 100.0 + 10.0 * s as f64; // far away, r = 0: inactive
        }
        p
    }

    pub(crate) fn numbers(xs: &[f64]) -> String {
        let mut s = String::new();
        json::write_f64_array(&mut s, xs).unwrap();
        s
    }

    pub(crate) fn run_json(extra: &str) -> String {
        format!(
            r#"{{"Run": {{"parameter": {}{extra}}}}}"#,
            numbers(&test_parameter())
        )
    }

    fn parse_ok<'a>(text: &str, run: &'a mut RunRequest) -> Request<'a> {
        parse_request(text.as_bytes(), None, run).unwrap_or_else(|e| panic!("{text}: {e:?}"))
    }

    fn parse_err(text: &[u8], token: Option<&str>) -> ProtocolError {
        let mut run = RunRequest::default();
        match parse_request(text, token, &mut run) {
            Ok(r) => panic!("{:?} should fail, got {r:?}", String::from_utf8_lossy(text)),
            Err(e) => e,
        }
    }

    #[test]
    fn ping_and_kill() {
        let mut run = RunRequest::default();
        assert!(matches!(
            parse_ok(r#"{"Ping": 7}"#, &mut run),
            Request::Ping(7)
        ));
        assert!(matches!(
            parse_ok(r#"{ "Ping" : -3 }"#, &mut run),
            Request::Ping(-3)
        ));
        assert!(matches!(
            parse_ok(r#"{"Kill": 1}"#, &mut run),
            Request::Kill(1)
        ));
        assert!(matches!(
            parse_ok(r#"{"Ping": 1e3}"#, &mut run),
            Request::Ping(1000)
        ));
        for bad in [
            r#"{"Ping": 1.5}"#,
            r#"{"Ping": "1"}"#,
            r#"{"Kill": null}"#,
            r#"{"Ping": 1e300}"#,
        ] {
            let e = parse_err(bad.as_bytes(), None);
            assert_eq!(e.code, ErrorCode::InvalidArgument.code());
            assert!(e.message.contains("integer"), "{}", e.message);
        }
        let mut out = String::new();
        encode_pong(&mut out, 7);
        assert_eq!(out, r#"{"Pong":7}"#);
        out.clear();
        encode_killed(&mut out, 1);
        assert_eq!(out, r#"{"Killed":1}"#);
    }

    #[test]
    fn run_minimal_and_full() {
        let mut run = RunRequest::default();
        let Request::Run(r) = parse_ok(&run_json(""), &mut run) else {
            panic!("not a Run")
        };
        assert_eq!(r.parameter(), &test_parameter()[..]);
        assert!(r.initial_guess().is_none());
        assert!(r.initial_lagrange_multipliers().is_none());
        assert!(r.initial_penalty().is_none());
        assert!(!r.cold_start());

        let extra = format!(
            r#", "initial_guess": {}, "initial_lagrange_multipliers": {}, "initial_penalty": 100"#,
            numbers(&[0.5; dims::NZ]),
            numbers(&vec![0.0; dims::NF])
        );
        let mut run = RunRequest::default();
        let Request::Run(r) = parse_ok(&run_json(&extra), &mut run) else {
            panic!("not a Run")
        };
        assert_eq!(r.initial_guess().unwrap(), &vec![0.5; dims::NZ][..]);
        assert_eq!(r.initial_lagrange_multipliers().unwrap().len(), dims::NF);
        assert_eq!(r.initial_penalty(), Some(100.0));

        let nulls = r#", "initial_guess": null, "initial_lagrange_multipliers": null, "initial_penalty": null, "cold_start": true"#;
        let Request::Run(r) = parse_ok(&run_json(nulls), &mut run) else {
            panic!("not a Run")
        };
        assert!(r.initial_guess().is_none() && r.initial_penalty().is_none());
        assert!(r.cold_start());
        // The token field is ignored when no token is configured.
        let text = format!(r#"{{"token": "x", {}"#, &run_json("")[1..]);
        assert!(matches!(parse_ok(&text, &mut run), Request::Run(_)));
    }

    #[test]
    fn invalid_request_1000() {
        let p = numbers(&test_parameter());
        let cases: Vec<(String, &str)> = vec![
            ("{\"Run\": ".into(), "malformed JSON"),
            ("[1]".into(), "expected a JSON object"),
            ("{}".into(), "missing request kind"),
            (r#"{"Jump": 1}"#.into(), "unknown request kind \"Jump\""),
            (
                r#"{"Ping": 1, "Kill": 1}"#.into(),
                "more than one request kind",
            ),
            (r#"{"Run": [1]}"#.into(), "Run expects an object"),
            (r#"{"Run": {}}"#.into(), "missing field \"parameter\""),
            (
                r#"{"Run": {"parameter": null}}"#.into(),
                "\"parameter\" must be an array of numbers, found null",
            ),
            (
                r#"{"Run": {"parameter": [1, "2"]}}"#.into(),
                "\"parameter\"[1] must be a finite number, found a string",
            ),
            (
                format!(r#"{{"Run": {{"parameter": {p}, "initial_guess": 3}}}}"#),
                "\"initial_guess\" must be an array",
            ),
            (
                format!(r#"{{"Run": {{"parameter": {p}, "initial_guess": [null]}}}}"#),
                "\"initial_guess\"[0]",
            ),
            (
                format!(r#"{{"Run": {{"parameter": {p}, "initial_penalty": 0}}}}"#),
                "\"initial_penalty\" must be a finite number > 0",
            ),
            (
                format!(r#"{{"Run": {{"parameter": {p}, "initial_penalty": -1}}}}"#),
                "initial_penalty",
            ),
            (
                format!(r#"{{"Run": {{"parameter": {p}, "initial_penalty": "10"}}}}"#),
                "initial_penalty",
            ),
            (
                format!(r#"{{"Run": {{"parameter": {p}, "cold_start": 1}}}}"#),
                "\"cold_start\" must be a boolean",
            ),
            (
                format!(r#"{{"Run": {{"parameter": {p}, "initial_gues": null}}}}"#),
                "unknown field \"initial_gues\"",
            ),
            (
                format!(r#"{{"Run": {{"parameter": {p}, "parameter": {p}}}}}"#),
                "duplicate key",
            ),
            (
                format!(
                    r#"{{"Run": {{"parameter": {p}, "cold_start": true, "initial_guess": []}}}}"#
                ),
                "contradicts",
            ),
            (r#"{"Run": {"parameter": [NaN]}}"#.into(), "NaN"),
            (r#"{"Run": {"parameter": [1e999]}}"#.into(), "out of range"),
        ];
        for (text, needle) in cases {
            let e = parse_err(text.as_bytes(), None);
            assert_eq!(e.code, ErrorCode::InvalidArgument.code(), "{text}");
            assert!(e.message.contains(needle), "{text}: {}", e.message);
        }
        let e = parse_err(b"{\"Ping\": \"\xff\"}", None);
        assert!(e.message.contains("UTF-8 at byte 10"), "{}", e.message);
    }

    #[test]
    fn length_errors_name_field_and_sizes() {
        let e = parse_err(br#"{"Run": {"parameter": [1, 2]}}"#, None);
        assert_eq!(e.code, ErrorCode::Parameter.code());
        let want = format!(
            "wrong length of \"parameter\": provided 2, expected {}",
            dims::NP
        );
        assert_eq!(e.message, want);

        let text = run_json(r#", "initial_guess": [1]"#);
        let e = parse_err(text.as_bytes(), None);
        assert_eq!(e.code, ErrorCode::InitialGuess.code());
        assert!(e.message.contains(&format!(
            "\"initial_guess\": provided 1, expected {}",
            dims::NZ
        )));

        let text = run_json(r#", "initial_lagrange_multipliers": []"#);
        let e = parse_err(text.as_bytes(), None);
        assert_eq!(e.code, ErrorCode::Multipliers.code());
        let want = format!(
            "\"initial_lagrange_multipliers\": provided 0, expected {}",
            dims::NF
        );
        assert!(e.message.contains(&want), "{}", e.message);
    }

    #[test]
    fn token_checks() {
        let e = parse_err(br#"{"Ping": 1}"#, Some("s3cret"));
        assert_eq!(e.code, ErrorCode::Unauthorized.code());
        let e = parse_err(br#"{"Ping": 1, "token": "s3creT"}"#, Some("s3cret"));
        assert_eq!(e.code, ErrorCode::Unauthorized.code());
        let e = parse_err(br#"{"Ping": 1, "token": 5}"#, Some("s3cret"));
        assert_eq!(e.code, ErrorCode::Unauthorized.code());
        let mut run = RunRequest::default();
        let r = parse_request(
            br#"{"token": "s3cret", "Ping": 2}"#,
            Some("s3cret"),
            &mut run,
        );
        assert!(matches!(r, Ok(Request::Ping(2))));
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"ab", b"abc"));
        assert!(!constant_time_eq(b"abcd", b"abc"));
        assert!(!constant_time_eq(b"", b"abc"));
        assert!(!constant_time_eq(b"\xff", b"\x00"));
    }

    #[test]
    fn error_encoding() {
        let mut out = String::new();
        encode_error(&mut out, 1600, "bad \"x\"\n");
        assert_eq!(
            out,
            r#"{"type":"Error","code":1600,"message":"bad \"x\"\n"}"#
        );
    }

    fn solve(state: &mut Session, text: &str) -> Value {
        let mut run = RunRequest::default();
        let Request::Run(req) = parse_ok(text, &mut run) else {
            panic!("not a Run")
        };
        let mut out = String::new();
        let result = state.solve_next(req.parameter(), &req.start());
        encode_run_result(&mut out, state, &result, req.omit_multipliers());
        json::parse(out.as_bytes()).unwrap()
    }

    #[test]
    fn omit_multipliers_leaves_them_out_of_the_answer_only() {
        let count = |v: &Value| {
            v.get("lagrange_multipliers")
                .unwrap()
                .as_array()
                .unwrap()
                .len()
        };
        let mut state = Session::new();
        let v = solve(&mut state, &run_json(r#", "omit_multipliers": true"#));
        assert_eq!(count(&v), 0);
        assert_eq!(
            v.get("solution").unwrap().as_array().unwrap().len(),
            dims::NZ
        );
        // The next answer (warm) has them: the server carried them all along.
        let v = solve(&mut state, &run_json(r#", "omit_multipliers": null"#));
        assert_eq!(count(&v), dims::NF);
        assert_eq!(
            v.get("initial_guess_source").unwrap().as_str(),
            Some("warm")
        );
        let v = solve(&mut state, &run_json(r#", "omit_multipliers": false"#));
        assert_eq!(count(&v), dims::NF);
        let e = parse_err(run_json(r#", "omit_multipliers": 1"#).as_bytes(), None);
        assert!(
            e.message.contains("\"omit_multipliers\" must be a boolean"),
            "{}",
            e.message
        );
        // The reused request forgets the flag.
        let mut run = RunRequest::default();
        let _ = parse_ok(&run_json(r#", "omit_multipliers": true"#), &mut run);
        let Request::Run(r) = parse_ok(&run_json(""), &mut run) else {
            panic!("not a Run")
        };
        assert!(!r.omit_multipliers());
    }

    #[test]
    fn run_response_fields_and_warm_start() {
        let mut state = Session::new();
        let v = solve(&mut state, &run_json(""));
        let keys: Vec<&str> = v
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, _)| k.as_str())
            .collect();
        assert_eq!(
            keys,
            [
                "exit_status",
                "num_outer_iterations",
                "num_inner_iterations",
                "last_problem_norm_fpr",
                "delta_y_norm_over_c",
                "f2_norm",
                "f_inf_norm",
                "solve_time_ms",
                "penalty",
                "num_unreachable",
                "num_violated",
                "max_depth",
                "num_gradient_evaluations",
                "num_cost_evaluations",
                "solution",
                "lagrange_multipliers",
                "cost",
                "violations",
                "initial_guess_source"
            ]
        );
        assert_eq!(
            v.get("solution").unwrap().as_array().unwrap().len(),
            dims::NZ
        );
        let y = v.get("lagrange_multipliers").unwrap().as_array().unwrap();
        assert_eq!(y.len(), dims::NF);
        let viol = v.get("violations").unwrap();
        for family in ["obstacle", "separation", "rate"] {
            assert!(viol.get(family).unwrap().as_f64().is_some(), "{family}");
        }
        assert_eq!(
            v.get("initial_guess_source").unwrap().as_str(),
            Some("cold")
        );
        assert!(state.warm_start().is_some());

        let v = solve(&mut state, &run_json(""));
        assert_eq!(
            v.get("initial_guess_source").unwrap().as_str(),
            Some("warm")
        );
        let v = solve(&mut state, &run_json(r#", "cold_start": true"#));
        assert_eq!(
            v.get("initial_guess_source").unwrap().as_str(),
            Some("cold")
        );
        let guess = format!(
            r#", "initial_guess": {}"#,
            numbers(state.warm_start().unwrap())
        );
        let v = solve(&mut state, &run_json(&guess));
        assert_eq!(
            v.get("initial_guess_source").unwrap().as_str(),
            Some("client")
        );
        state.reset_warm_start();
        let v = solve(&mut state, &run_json(""));
        assert_eq!(
            v.get("initial_guess_source").unwrap().as_str(),
            Some("cold")
        );
    }

    /// An Infeasible report's status and violation left reach the answer as they are.
    #[test]
    fn infeasible_answer_carries_the_violation_left() {
        let report = Report {
            exit_status: crate::ExitStatus::Infeasible,
            num_outer_iterations: 3,
            num_inner_iterations: 40,
            last_problem_norm_fpr: 1e-6,
            delta_y_norm_over_c: 0.0,
            f2_norm: 0.5,
            f_inf_norm: 0.25,
            cost: 1.5,
            num_unreachable: 1,
            num_violated: 4,
            max_depth: 0.125,
            penalty: 1e4,
            solve_time: std::time::Duration::from_micros(1500),
            num_psi_evaluations: 7,
            num_grad_evaluations: 50,
        };
        let (z, y) = (vec![0.5; dims::NZ], vec![0.0; dims::NF]);
        let output = SolveOutput {
            report: &report,
            solution: &z,
            multipliers: &y,
            violations: [0.0, 0.125, 0.0],
            source: GuessSource::Warm,
        };
        let mut out = String::new();
        encode_solution(&mut out, &output).unwrap();
        let v = json::parse(out.as_bytes()).unwrap();
        assert_eq!(v.get("exit_status").unwrap().as_str(), Some("Infeasible"));
        assert_eq!(v.get("num_unreachable").unwrap().as_f64(), Some(1.0));
        assert_eq!(v.get("num_violated").unwrap().as_f64(), Some(4.0));
        assert_eq!(v.get("max_depth").unwrap().as_f64(), Some(0.125));
        assert_eq!(v.get("f_inf_norm").unwrap().as_f64(), Some(0.25));
        // A non-finite depth is refused like every other number (the caller answers 2000).
        let bad = Report {
            max_depth: f64::NAN,
            ..report
        };
        let output = SolveOutput {
            report: &bad,
            ..output
        };
        out.clear();
        assert!(encode_solution(&mut out, &output).is_err());
    }
}
