//! TCP server of the generated solver (OpEn-compatible protocol, see docs/protocol.md).
//!
//! Prints `cnmpc-gen server <NAME> listening on IP:PORT` once ready. A `Kill` request is
//! acknowledged, then the process exits with status 0; Ctrl-C / SIGTERM kill it.

use cnmpc_solver::dims;
use cnmpc_solver::net::server::{log, Config, Server, DEFAULT_MAX_CONNECTIONS};
use std::io::Write;
use std::process::ExitCode;
use std::time::Duration;

/// Environment variable read for the token when `--token` is not given (keeps it out of
/// the process list).
const TOKEN_ENV: &str = "CNMPC_SERVER_TOKEN";

/// What the command line asks for.
#[derive(Debug)]
enum Action {
    Serve(Config),
    Help,
    Version,
}

fn usage() -> String {
    format!(
        "cnmpc-gen TCP server for problem {name}\n\
         \n\
         Usage: server [OPTIONS]\n\
         \n\
         Options:\n\
         \x20 --ip <ADDR>                 address to bind [default: {ip}]\n\
         \x20 --port <PORT>               port to bind, 0 = any free port [default: {port}]\n\
         \x20 --token <SECRET>            require \"token\": \"<SECRET>\" in every request\n\
         \x20                             (also read from ${env}; default: {token})\n\
         \x20 --max-request-bytes <N>     largest request accepted [default: {max}]\n\
         \x20 --read-timeout-ms <MS>      time allowed to receive a request [default: {timeout}]\n\
         \x20 --max-connections <N>       connections served at once [default: {conns}]\n\
         \x20 --threads <N>               solver threads, 1 to 64 (same answers) [default: {threads}]\n\
         \x20 -h, --help                  print this help\n\
         \x20 -V, --version               print the version\n",
        name = dims::NAME,
        ip = dims::SERVER_IP,
        port = dims::SERVER_PORT,
        env = TOKEN_ENV,
        token = if dims::TOKEN.is_some() {
            "build-time token"
        } else {
            "none"
        },
        max = dims::MAX_REQUEST_BYTES,
        timeout = dims::READ_TIMEOUT_MS,
        conns = DEFAULT_MAX_CONNECTIONS,
        threads = cnmpc_solver::default_threads(),
    )
}

/// Parses the command line (without the program name). `env_token` is `$CNMPC_SERVER_TOKEN`.
fn parse_args<I>(args: I, env_token: Option<String>) -> Result<Action, String>
where
    I: IntoIterator<Item = String>,
{
    let mut config = Config::default();
    if let Some(t) = env_token {
        config.token = Some(t);
    }
    let mut args = args.into_iter();
    while let Some(arg) = args.next() {
        let (name, inline) = match arg.split_once('=') {
            Some((n, v)) if n.starts_with("--") => (n.to_string(), Some(v.to_string())),
            _ => (arg.clone(), None),
        };
        match name.as_str() {
            "-h" | "--help" => return Ok(Action::Help),
            "-V" | "--version" => return Ok(Action::Version),
            "--ip"
            | "--port"
            | "--token"
            | "--max-request-bytes"
            | "--read-timeout-ms"
            | "--max-connections"
            | "--threads" => {
                let value = match inline {
                    Some(v) => v,
                    None => args
                        .next()
                        .ok_or_else(|| format!("option {name} needs a value"))?,
                };
                apply(&mut config, &name, &value)?;
            }
            _ => return Err(format!("unknown argument {arg:?}")),
        }
    }
    if config.token.as_deref() == Some("") {
        return Err("the token must not be empty".into());
    }
    Ok(Action::Serve(config))
}

/// Sets one option.
fn apply(config: &mut Config, name: &str, value: &str) -> Result<(), String> {
    match name {
        "--ip" => config.ip = value.to_string(),
        "--port" => config.port = number(name, value)?,
        "--token" => config.token = Some(value.to_string()),
        "--max-request-bytes" => config.max_request_bytes = positive(name, value)?,
        "--read-timeout-ms" => {
            config.read_timeout = Duration::from_millis(positive::<u64>(name, value)?)
        }
        "--max-connections" => config.max_connections = positive(name, value)?,
        "--threads" => {
            config.threads = positive(name, value)?;
            if config.threads > cnmpc_solver::mpc::MAX_THREADS {
                return Err(format!(
                    "{name} must be at most {}",
                    cnmpc_solver::mpc::MAX_THREADS
                ));
            }
        }
        _ => return Err(format!("unknown option {name}")),
    }
    Ok(())
}

fn number<T: std::str::FromStr>(name: &str, value: &str) -> Result<T, String> {
    value
        .parse()
        .map_err(|_| format!("invalid value {value:?} for {name}"))
}

fn positive<T: std::str::FromStr + PartialEq + Default>(
    name: &str,
    value: &str,
) -> Result<T, String> {
    let v: T = number(name, value)?;
    if v == T::default() {
        return Err(format!("{name} must be > 0"));
    }
    Ok(v)
}

/// Warns on stderr when the server is reachable from other hosts.
fn warn_if_exposed(server: &Server) {
    let Ok(addr) = server.local_addr() else {
        return;
    };
    if addr.ip().is_loopback() {
        return;
    }
    if server.config().token.is_none() {
        log(format_args!(
            "warning: listening on non-loopback address {addr} without a token: the protocol \
             has no authentication, anyone who can reach this port can run and kill the solver \
             (use --token or bind 127.0.0.1)"
        ));
    } else {
        log(format_args!(
            "warning: listening on non-loopback address {addr}: the token and all data travel \
             unencrypted (no TLS); use a trusted network or a tunnel"
        ));
    }
}

fn main() -> ExitCode {
    let env_token = std::env::var(TOKEN_ENV).ok();
    let config = match parse_args(std::env::args().skip(1), env_token) {
        Ok(Action::Serve(config)) => config,
        Ok(Action::Help) => {
            print!("{}", usage());
            return ExitCode::SUCCESS;
        }
        Ok(Action::Version) => {
            println!(
                "cnmpc-gen server {} {}",
                dims::NAME,
                env!("CARGO_PKG_VERSION")
            );
            return ExitCode::SUCCESS;
        }
        Err(msg) => {
            eprintln!("error: {msg}\n\n{}", usage());
            return ExitCode::from(2);
        }
    };
    let (ip, port) = (config.ip.clone(), config.port);
    let server = match Server::bind(config) {
        Ok(server) => server,
        Err(e) => {
            eprintln!("error: cannot listen on {ip}:{port}: {e}");
            return ExitCode::FAILURE;
        }
    };
    warn_if_exposed(&server);
    let addr = server
        .local_addr()
        .map_or_else(|_| format!("{ip}:{port}"), |a| a.to_string());
    let mut stdout = std::io::stdout().lock();
    let _ = writeln!(
        stdout,
        "cnmpc-gen server {} listening on {addr}",
        dims::NAME
    );
    let _ = stdout.flush();
    drop(stdout);
    match server.run() {
        Ok(()) => {
            log(format_args!("stopped by a Kill request"));
            // Exit now: connection threads still running are ended with the process.
            std::process::exit(0)
        }
        Err(e) => {
            eprintln!("error: server failed: {e}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| s.to_string()).collect()
    }

    fn serve(list: &[&str]) -> Config {
        match parse_args(args(list), None) {
            Ok(Action::Serve(c)) => c,
            other => panic!("{list:?}: {other:?}"),
        }
    }

    #[test]
    fn defaults_and_options() {
        let c = serve(&[]);
        assert_eq!(c.ip, dims::SERVER_IP);
        assert_eq!(c.port, dims::SERVER_PORT);
        assert_eq!(c.max_request_bytes, dims::MAX_REQUEST_BYTES);
        let c = serve(&[
            "--ip",
            "0.0.0.0",
            "--port=7000",
            "--token",
            "t",
            "--max-request-bytes",
            "99",
            "--read-timeout-ms=250",
            "--max-connections",
            "3",
            "--threads=2",
        ]);
        assert_eq!((c.ip.as_str(), c.port), ("0.0.0.0", 7000));
        assert_eq!(c.token.as_deref(), Some("t"));
        assert_eq!(c.max_request_bytes, 99);
        assert_eq!(c.read_timeout, Duration::from_millis(250));
        assert_eq!(c.max_connections, 3);
        assert_eq!(c.threads, 2);
        assert_eq!(serve(&[]).threads, cnmpc_solver::default_threads());
        let c = match parse_args(args(&[]), Some("envtok".into())) {
            Ok(Action::Serve(c)) => c,
            other => panic!("{other:?}"),
        };
        assert_eq!(c.token.as_deref(), Some("envtok"));
        assert!(matches!(
            parse_args(args(&["--help"]), None),
            Ok(Action::Help)
        ));
        assert!(matches!(
            parse_args(args(&["-V"]), None),
            Ok(Action::Version)
        ));
    }

    #[test]
    fn bad_arguments() {
        for bad in [
            &["--port"][..],
            &["--port", "x"],
            &["--port", "70000"],
            &["--max-request-bytes", "0"],
            &["--read-timeout-ms", "-1"],
            &["--token="],
            &["--threads", "0"],
            &["--threads", "65"],
            &["--frobnicate"],
            &["extra"],
        ] {
            assert!(parse_args(args(bad), None).is_err(), "{bad:?}");
        }
        assert!(usage().contains("--read-timeout-ms"));
    }
}
