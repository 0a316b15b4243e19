//! The TCP server: listener, connections, framing, limits and concurrency (docs/protocol.md).
//!
//! * One thread per connection, at most [`Config::max_connections`] at once; beyond that a
//!   connection gets error 4002 and is closed. A connection gives its slot back as soon as it
//!   is done, before its last answer is written or its socket closed, so a client that has
//!   seen the end of a connection is never refused as busy (unless every closing slot is taken,
//!   see below).
//! * Threads are bounded: every connection thread holds a slot for its whole life. A served
//!   connection holds one of [`Config::max_connections`] connection slots; it trades it for
//!   one of `max_connections * CLOSERS_PER_SLOT` closing slots to write its last answer and
//!   drain, and keeps its connection slot through that close when no closing slot is free. A
//!   "busy" answer is written under a closing slot, or not at all. So at most
//!   `max_connections * (1 + CLOSERS_PER_SLOT)` connection threads exist at once.
//! * Framing: a request ends when one complete top-level JSON object (or array) has been
//!   received (a string-aware bracket scanner, so pretty-printed JSON works) or at EOF. Each
//!   response is the JSON text followed by `"\n"`. After answering, the server keeps reading the
//!   same connection (persistent mode); an OpEn client (send, half-close, read to EOF) works
//!   unchanged.
//! * Limits: request size (error 1000, then close), read deadline per request (drop), write
//!   timeout. A panic in a connection is caught; a poisoned solver lock is recovered.
//! * `Ping` never takes the solver lock, so it is answered during a long solve.
//! * One [`Session`] per server executes every `Run` (one warm start shared by all clients).

use crate::dims;
use crate::net::protocol::{self, Request, RunRequest};
use crate::session::Session;
use crate::ErrorCode;
use std::io::{self, ErrorKind, Read, Write};
use std::net::{Ipv4Addr, Ipv6Addr, Shutdown, SocketAddr, TcpListener, TcpStream};
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread;
use std::time::{Duration, Instant};

/// Default bound on simultaneous connections.
pub const DEFAULT_MAX_CONNECTIONS: usize = 16;

/// Threads answering "busy" or draining a finished connection (each lives at most
/// [`LINGER`] past its last write) per connection slot; beyond that, a busy connection is
/// closed without an answer and a finished one drains under its connection slot.
const CLOSERS_PER_SLOT: usize = 4;

/// Largest accepted `max_request_bytes` (1 GiB).
pub const MAX_REQUEST_BYTES_LIMIT: usize = 1 << 30;

/// Largest accepted `read_timeout` (one day).
pub const MAX_TIMEOUT: Duration = Duration::from_secs(86_400);

/// Size of one read from a socket.
const READ_CHUNK: usize = 64 * 1024;

/// How long a closing connection is drained (so the peer sees our last response, not a reset).
const LINGER: Duration = Duration::from_millis(500);

/// Most bytes discarded while draining a closing connection.
const LINGER_BYTES: usize = 1 << 20;

/// Server settings. `Config::default()` takes the build-time defaults of `dims`.
#[derive(Debug, Clone)]
pub struct Config {
    /// Address to bind (an IP address or a host name).
    pub ip: String,
    /// Port to bind (0: any free port).
    pub port: u16,
    /// Shared secret every request must carry as `"token"` (None: no token).
    pub token: Option<String>,
    /// Largest request accepted, in bytes (leading whitespace not counted).
    pub max_request_bytes: usize,
    /// Time allowed to receive each request, counted from the connection's accept or from the
    /// previous response; also the write timeout.
    pub read_timeout: Duration,
    /// Most connections served at once.
    pub max_connections: usize,
    /// Threads of the solver (1 to [`crate::mpc::MAX_THREADS`]; answers do not depend on it).
    pub threads: usize,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            ip: dims::SERVER_IP.to_string(),
            port: dims::SERVER_PORT,
            token: dims::TOKEN.map(str::to_string),
            max_request_bytes: dims::MAX_REQUEST_BYTES,
            read_timeout: Duration::from_millis(dims::READ_TIMEOUT_MS),
            max_connections: DEFAULT_MAX_CONNECTIONS,
            threads: crate::default_threads(),
        }
    }
}

/// State shared by the accept loop and the connection threads.
struct Shared {
    config: Config,
    session: Mutex<Session>,
    active: AtomicUsize,
    closing: AtomicUsize,
    stopping: AtomicBool,
    events: Mutex<mpsc::Sender<Event>>,
}

/// What ends [`Server::run`].
enum Event {
    Kill,
}

/// A bound server, ready to [`run`](Server::run).
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
    events: mpsc::Receiver<Event>,
}

impl Server {
    /// Validates `config`, creates the solver (all its memory) and binds the listener.
    pub fn bind(config: Config) -> io::Result<Server> {
        validate(&config)?;
        let mut session = Session::new();
        session
            .solver_mut()
            .set_threads(config.threads)
            .map_err(|e| io::Error::other(e.to_string()))?;
        let listener = TcpListener::bind((config.ip.as_str(), config.port))?;
        let (tx, rx) = mpsc::channel();
        let shared = Arc::new(Shared {
            config,
            session: Mutex::new(session),
            active: AtomicUsize::new(0),
            closing: AtomicUsize::new(0),
            stopping: AtomicBool::new(false),
            events: Mutex::new(tx),
        });
        Ok(Server {
            listener,
            shared,
            events: rx,
        })
    }

    /// The bound address (with the actual port when `port` was 0).
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// The configuration in use.
    pub fn config(&self) -> &Config {
        &self.shared.config
    }

    /// Serves until a `Kill` request has been acknowledged (then returns `Ok`), or until
    /// the listener fails. Connections still running are left to the caller (the binary
    /// exits the process).
    pub fn run(self) -> io::Result<()> {
        let addr = self.listener.local_addr()?;
        let shared = Arc::clone(&self.shared);
        let listener = self.listener;
        thread::Builder::new()
            .name("cnmpc-accept".into())
            .spawn(move || accept_loop(listener, shared))?;
        let event = self.events.recv();
        self.shared.stopping.store(true, Ordering::SeqCst);
        wake(addr);
        match event {
            Ok(Event::Kill) => Ok(()),
            Err(_) => Err(io::Error::other("accept loop ended")),
        }
    }
}

/// Writes one line to stderr, prefixed; never panics (unlike `eprintln!` on a broken pipe).
pub fn log(message: std::fmt::Arguments<'_>) {
    let _ = writeln!(io::stderr().lock(), "cnmpc-gen server: {message}");
}

fn validate(config: &Config) -> io::Result<()> {
    let bad = |msg: &str| Err(io::Error::new(ErrorKind::InvalidInput, msg.to_string()));
    if config.max_request_bytes == 0 || config.max_request_bytes > MAX_REQUEST_BYTES_LIMIT {
        return bad("max_request_bytes must be in 1..=2^30");
    }
    if config.read_timeout.is_zero() || config.read_timeout > MAX_TIMEOUT {
        return bad("read_timeout must be > 0 and at most one day");
    }
    if config.max_connections == 0 {
        return bad("max_connections must be > 0");
    }
    if config.token.as_deref() == Some("") {
        return bad("token must not be empty");
    }
    if !(1..=crate::mpc::MAX_THREADS).contains(&config.threads) {
        return bad("threads must be in 1..=64");
    }
    Ok(())
}

/// Unblocks the accept loop after a Kill (best effort).
fn wake(addr: SocketAddr) {
    let mut target = addr;
    if target.ip().is_unspecified() {
        target.set_ip(match addr {
            SocketAddr::V4(_) => Ipv4Addr::LOCALHOST.into(),
            SocketAddr::V6(_) => Ipv6Addr::LOCALHOST.into(),
        });
    }
    let _ = TcpStream::connect_timeout(&target, Duration::from_millis(200));
}

fn send_event(shared: &Shared, event: Event) {
    let tx = shared.events.lock().unwrap_or_else(|p| p.into_inner());
    let _ = tx.send(event);
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>) {
    let mut failing = false;
    loop {
        let accepted = listener.accept();
        if shared.stopping.load(Ordering::SeqCst) {
            return;
        }
        match accepted {
            Ok((stream, _)) => {
                failing = false;
                dispatch(stream, &shared);
            }
            Err(e) => {
                // EMFILE and friends: log once per burst, back off instead of spinning, and
                // never give up.
                if !failing {
                    log(format_args!("accept failed: {e}"));
                }
                failing = true;
                thread::sleep(Duration::from_millis(10));
            }
        }
    }
}

/// Decrements a counter when dropped (also on panic).
struct Slot {
    shared: Arc<Shared>,
    counter: fn(&Shared) -> &AtomicUsize,
}

impl Drop for Slot {
    fn drop(&mut self) {
        (self.counter)(&self.shared).fetch_sub(1, Ordering::SeqCst);
    }
}

/// Takes a slot of `counter` if fewer than `limit` are taken.
fn take_slot(
    shared: &Arc<Shared>,
    counter: fn(&Shared) -> &AtomicUsize,
    limit: usize,
) -> Option<Slot> {
    let c = counter(shared);
    let mut n = c.load(Ordering::SeqCst);
    loop {
        if n >= limit {
            return None;
        }
        match c.compare_exchange(n, n + 1, Ordering::SeqCst, Ordering::SeqCst) {
            Ok(_) => {
                return Some(Slot {
                    shared: Arc::clone(shared),
                    counter,
                })
            }
            Err(actual) => n = actual,
        }
    }
}

/// A slot of [`Shared::closing`], if one is free.
fn take_closing_slot(shared: &Arc<Shared>) -> Option<Slot> {
    let limit = shared.config.max_connections * CLOSERS_PER_SLOT;
    take_slot(shared, |s| &s.closing, limit)
}

/// Serves an accepted connection on its own thread, or rejects it when all slots are taken.
fn dispatch(stream: TcpStream, shared: &Arc<Shared>) {
    let limit = shared.config.max_connections;
    if let Some(slot) = take_slot(shared, |s| &s.active, limit) {
        spawn_worker("cnmpc-conn", stream, slot, serve_connection);
    } else if let Some(slot) = take_closing_slot(shared) {
        spawn_worker("cnmpc-busy", stream, slot, reject_busy);
    }
    // else: flooded; dropping the socket closes it.
}

/// Runs `work` on a new thread, which owns `slot` (given back however the work ends, panics
/// included, or at once if the thread cannot be spawned).
fn spawn_worker(name: &str, stream: TcpStream, slot: Slot, work: fn(TcpStream, &Shared, Slot)) {
    let spawned = thread::Builder::new().name(name.into()).spawn(move || {
        let shared = Arc::clone(&slot.shared);
        let result = panic::catch_unwind(AssertUnwindSafe(|| work(stream, &shared, slot)));
        if result.is_err() {
            log(format_args!(
                "connection handler panicked (connection dropped)"
            ));
        }
    });
    if let Err(e) = spawned {
        log(format_args!("cannot spawn a connection thread: {e}"));
    }
}

/// Answers 4002 and closes; the closing slot is held to the end (it bounds these threads).
fn reject_busy(mut stream: TcpStream, shared: &Shared, _closing: Slot) {
    let _ = stream.set_write_timeout(Some(LINGER));
    let mut out = String::new();
    let msg = format!(
        "server busy: {} connections already open, try again later",
        shared.config.max_connections
    );
    protocol::encode_error(&mut out, ErrorCode::ServerBusy.code(), &msg);
    out.push('\n');
    let _ = stream.write_all(out.as_bytes());
    close_gracefully(&mut stream);
}

/// Half-closes, then discards input for a short while so the peer reads our last response
/// instead of a connection reset.
fn close_gracefully(stream: &mut TcpStream) {
    let _ = stream.shutdown(Shutdown::Write);
    let deadline = Instant::now() + LINGER;
    let mut sink = [0u8; 4096];
    let mut drained = 0;
    while drained < LINGER_BYTES {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() || stream.set_read_timeout(Some(left)).is_err() {
            return;
        }
        match stream.read(&mut sink) {
            Ok(0) => return,
            Ok(n) => drained += n,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(_) => return,
        }
    }
}

/// Locks the session, recovering from a poisoned lock (the warm start is then dropped).
fn lock_session(shared: &Shared) -> MutexGuard<'_, Session> {
    match shared.session.lock() {
        Ok(guard) => guard,
        Err(poisoned) => {
            let mut guard = poisoned.into_inner();
            guard.reset_warm_start();
            shared.session.clear_poison();
            log(format_args!("recovered the solver lock after a panic"));
            guard
        }
    }
}

/// Result of scanning a buffer for the end of one top-level JSON value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Scan {
    /// The value ends just before this byte index.
    Complete(usize),
    /// More bytes are needed (`started`: the value has begun).
    Incomplete {
        /// Whether a non-whitespace byte has been seen.
        started: bool,
    },
    /// The first non-whitespace byte cannot start a request.
    Invalid(u8),
}

/// Incremental, string-aware bracket scanner finding where a top-level JSON object or
/// array ends (or where a bracket does not match). It does not validate JSON (the parser does); it only frames. Call
/// [`scan`](FrameScanner::scan) again with the same, grown buffer after `Incomplete`; call
/// [`reset`](FrameScanner::reset) after consuming a frame.
#[derive(Debug, Default, Clone)]
pub struct FrameScanner {
    pos: usize,
    /// Expected closing brackets of the open arrays/objects, innermost last.
    open: Vec<u8>,
    started: bool,
    in_string: bool,
    escape: bool,
}

impl FrameScanner {
    /// Forgets all state (for the next frame, at the start of the buffer).
    pub fn reset(&mut self) {
        self.pos = 0;
        self.open.clear();
        self.started = false;
        self.in_string = false;
        self.escape = false;
    }

    /// Continues scanning `buf` where the previous call stopped.
    pub fn scan(&mut self, buf: &[u8]) -> Scan {
        while let Some(&b) = buf.get(self.pos) {
            self.pos += 1;
            if !self.started {
                match b {
                    b' ' | b'\t' | b'\n' | b'\r' => continue,
                    b'{' | b'[' => {
                        self.started = true;
                        self.open.push(closer(b));
                        continue;
                    }
                    other => return Scan::Invalid(other),
                }
            }
            if self.in_string {
                if self.escape {
                    self.escape = false;
                } else if b == b'\\' {
                    self.escape = true;
                } else if b == b'"' {
                    self.in_string = false;
                }
                continue;
            }
            if b == b'"' {
                self.in_string = true;
            } else if b == b'{' || b == b'[' {
                self.open.push(closer(b));
            } else if b == b'}' || b == b']' {
                // A mismatched bracket ends the frame too: the parser reports it and the
                // connection resynchronises on the next bytes.
                let matched = self.open.pop() == Some(b);
                if !matched || self.open.is_empty() {
                    return Scan::Complete(self.pos);
                }
            }
        }
        Scan::Incomplete {
            started: self.started,
        }
    }
}

/// The closing bracket of an opening one.
fn closer(open: u8) -> u8 {
    if open == b'{' {
        b'}'
    } else {
        b']'
    }
}

/// What the reader produced.
enum Frame {
    /// A request: `buf[..len]`.
    Request(usize),
    /// The peer closed (or stalled, or failed) between requests: just close.
    Closed,
    /// Answer this error, then close.
    Fatal(String),
}

/// Per-connection state; the buffers are reused across requests.
struct Connection<'a> {
    /// The connection slot, given back by [`Connection::send_last`] before a last answer when
    /// a closing slot is free, else dropped before `stream` (fields drop in order).
    slot: Option<Slot>,
    stream: TcpStream,
    shared: &'a Shared,
    buf: Vec<u8>,
    scanner: FrameScanner,
    eof: bool,
    deadline: Instant,
    out: String,
    run: RunRequest,
}

fn serve_connection(stream: TcpStream, shared: &Shared, slot: Slot) {
    let timeout = shared.config.read_timeout;
    let _ = stream.set_nodelay(true);
    let _ = stream.set_write_timeout(Some(timeout));
    let mut conn = Connection {
        slot: Some(slot),
        stream,
        shared,
        buf: Vec::new(),
        scanner: FrameScanner::default(),
        eof: false,
        deadline: Instant::now() + timeout,
        out: String::new(),
        run: RunRequest::default(),
    };
    conn.serve();
}

/// What to do after answering a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum After {
    Continue,
    Close,
    Kill,
}

impl Connection<'_> {
    fn serve(&mut self) {
        loop {
            match self.next_frame() {
                Frame::Closed => return,
                Frame::Fatal(message) => {
                    self.out.clear();
                    let code = ErrorCode::InvalidArgument.code();
                    protocol::encode_error(&mut self.out, code, &message);
                    self.send_last();
                    return;
                }
                Frame::Request(len) => {
                    let after = self.answer(len);
                    self.buf.drain(..len);
                    self.scanner.reset();
                    match after {
                        After::Continue => {
                            if !self.send() {
                                return;
                            }
                            self.deadline = Instant::now() + self.shared.config.read_timeout;
                        }
                        After::Close => {
                            self.send_last();
                            return;
                        }
                        After::Kill => {
                            if self.send_last() {
                                send_event(self.shared, Event::Kill);
                            }
                            return;
                        }
                    }
                }
            }
        }
    }

    /// Writes `self.out` as the last answer and closes gracefully (false, without the close:
    /// the write failed). Nothing more will be read, so the connection slot is given back
    /// first when a closing slot is free to hold this thread instead; else the connection
    /// slot is kept to the end (every thread holds a slot: that bounds them).
    fn send_last(&mut self) -> bool {
        let closing = self
            .slot
            .as_ref()
            .and_then(|slot| take_closing_slot(&slot.shared));
        if closing.is_some() {
            self.slot = None;
        }
        if !self.send() {
            return false;
        }
        close_gracefully(&mut self.stream);
        true
    }

    /// Parses and executes `buf[..len]`, leaving the response in `self.out`.
    fn answer(&mut self, len: usize) -> After {
        self.out.clear();
        let token = self.shared.config.token.as_deref();
        match protocol::parse_request(&self.buf[..len], token, &mut self.run) {
            Err(e) => {
                protocol::encode_error(&mut self.out, e.code, &e.message);
                if e.code == ErrorCode::Unauthorized.code() {
                    After::Close
                } else {
                    After::Continue
                }
            }
            Ok(Request::Ping(n)) => {
                protocol::encode_pong(&mut self.out, n);
                After::Continue
            }
            Ok(Request::Kill(n)) => {
                protocol::encode_killed(&mut self.out, n);
                After::Kill
            }
            Ok(Request::Run(req)) => {
                let mut session = lock_session(self.shared);
                let result = session.solve_next(req.parameter(), &req.start());
                protocol::encode_run_result(
                    &mut self.out,
                    &session,
                    &result,
                    req.omit_multipliers(),
                );
                After::Continue
            }
        }
    }

    /// Writes `self.out` and a newline; false (after at most one log line) on failure.
    fn send(&mut self) -> bool {
        self.out.push('\n');
        match self.stream.write_all(self.out.as_bytes()) {
            Ok(()) => true,
            Err(e) => {
                log(format_args!("could not write a response: {e}"));
                false
            }
        }
    }

    /// Reads until one request is framed, the peer is gone, or a limit is hit.
    fn next_frame(&mut self) -> Frame {
        let max = self.shared.config.max_request_bytes;
        loop {
            match self.scanner.scan(&self.buf) {
                Scan::Complete(len) if len > max => return too_large(max),
                Scan::Complete(len) => return Frame::Request(len),
                Scan::Invalid(b) => return invalid_start(b),
                Scan::Incomplete { started: false } => {
                    // Only whitespace so far: drop it so it never counts against the limit.
                    self.buf.clear();
                    self.scanner.reset();
                }
                Scan::Incomplete { started: true } if self.buf.len() > max => {
                    return too_large(max)
                }
                Scan::Incomplete { started: true } => {}
            }
            if self.eof {
                // A truncated request: hand it to the parser, which reports where it ends.
                return match self.buf.len() {
                    0 => Frame::Closed,
                    n => Frame::Request(n),
                };
            }
            if !self.fill(max) {
                return Frame::Closed;
            }
        }
    }

    /// Reads more bytes (never more than one past the limit). False: timeout or error.
    fn fill(&mut self, max: usize) -> bool {
        let want = READ_CHUNK.min(max + 1 - self.buf.len().min(max));
        let old = self.buf.len();
        self.buf.resize(old + want, 0);
        let result = loop {
            let left = self.deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || self.stream.set_read_timeout(Some(left)).is_err() {
                break Err(());
            }
            match self.stream.read(&mut self.buf[old..]) {
                Ok(n) => break Ok(n),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(_) => break Err(()),
            }
        };
        match result {
            Ok(n) => {
                self.buf.truncate(old + n);
                self.eof = n == 0;
                true
            }
            Err(()) => {
                self.buf.truncate(old);
                false
            }
        }
    }
}

fn too_large(max: usize) -> Frame {
    Frame::Fatal(format!(
        "invalid request: request too large (more than {max} bytes, the server's \
         max_request_bytes; raise server.max_request_bytes in the problem file and rebuild, \
         or start the server with --max-request-bytes N)"
    ))
}

fn invalid_start(b: u8) -> Frame {
    let shown = if b.is_ascii_graphic() {
        format!("{:?}", b as char)
    } else {
        format!("byte 0x{b:02x}")
    };
    Frame::Fatal(format!(
        "invalid request: a request must be a JSON object such as {{\"Ping\": 1}}, found {shown}"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::json::{self, Value};
    use crate::net::protocol::tests::{numbers, run_json, test_parameter};
    use std::io::BufRead;

    fn scan_all(s: &[u8]) -> Scan {
        FrameScanner::default().scan(s)
    }

    #[test]
    fn scanner_frames() {
        assert_eq!(scan_all(b"{}"), Scan::Complete(2));
        assert_eq!(
            scan_all(b"  \n{\"a\": [1, {\"b\": 2}]} {"),
            Scan::Complete(23)
        );
        assert_eq!(scan_all(b"{\"a\": \"}]\\\"{\"}x"), Scan::Complete(14));
        assert_eq!(scan_all(b"[1,2]"), Scan::Complete(5));
        // A mismatched bracket ends the frame (the parser then reports the error).
        assert_eq!(scan_all(b"{\"a\": [} {\"Ping\": 1}"), Scan::Complete(8));
        assert_eq!(scan_all(b"[{]}"), Scan::Complete(3));
        assert_eq!(scan_all(b"   "), Scan::Incomplete { started: false });
        assert_eq!(
            scan_all(b" {\"a\": \"}"),
            Scan::Incomplete { started: true }
        );
        assert_eq!(scan_all(b"xyz"), Scan::Invalid(b'x'));
        assert_eq!(scan_all(b" \"str\""), Scan::Invalid(b'"'));
        // Byte-by-byte feeding gives the same answer (partial reads).
        let text = b"{\n  \"Run\": {\"parameter\": [1, 2], \"s\": \"a\\\\\"}\n}\n";
        let mut sc = FrameScanner::default();
        let mut result = None;
        for end in 1..=text.len() {
            if let Scan::Complete(n) = sc.scan(&text[..end]) {
                result = Some(n);
                break;
            }
        }
        assert_eq!(result, Some(text.len() - 1));
    }

    fn start(config: Config) -> SocketAddr {
        start_shared(config).0
    }

    /// A running server's address and state (to look at its slot counters).
    fn start_shared(config: Config) -> (SocketAddr, Arc<Shared>) {
        let server = Server::bind(config).unwrap();
        let addr = server.local_addr().unwrap();
        let shared = Arc::clone(&server.shared);
        thread::spawn(move || server.run());
        (addr, shared)
    }

    /// Connection slots taken right now.
    fn active(shared: &Shared) -> usize {
        shared.active.load(Ordering::SeqCst)
    }

    fn test_config() -> Config {
        Config {
            ip: "127.0.0.1".into(),
            port: 0,
            token: None,
            max_request_bytes: 1 << 20,
            read_timeout: Duration::from_secs(5),
            max_connections: 4,
            threads: 1,
        }
    }

    fn connect(addr: SocketAddr) -> TcpStream {
        let s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        s
    }

    /// OpEn style: send, half-close, read to EOF.
    fn one_shot(addr: SocketAddr, request: &[u8]) -> String {
        let mut s = connect(addr);
        s.write_all(request).unwrap();
        s.shutdown(Shutdown::Write).unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    fn parse(line: &str) -> Value {
        json::parse(line.trim_end().as_bytes()).unwrap_or_else(|e| panic!("{line:?}: {e}"))
    }

    fn code(v: &Value) -> f64 {
        v.get("code").and_then(Value::as_f64).unwrap_or(0.0)
    }

    #[test]
    fn one_shot_ping_and_run() {
        let addr = start(test_config());
        let out = one_shot(addr, br#"{ "Ping" : 42 }"#);
        assert_eq!(out, "{\"Pong\":42}\n");
        let out = one_shot(addr, run_json("").as_bytes());
        let v = parse(&out);
        assert!(v.get("exit_status").is_some(), "{out}");
        assert_eq!(out.matches('\n').count(), 1);
        let out = one_shot(addr, b"{\"Run\": {\"parameter\": [1]}}");
        assert_eq!(code(&parse(&out)), 3003.0);
        // Truncated at EOF: parsed as is, error 1000 with the offset.
        let out = one_shot(addr, b"{\"Ping\": 1");
        assert_eq!(code(&parse(&out)), 1000.0);
        assert!(out.contains("end of input"), "{out}");
        // Empty connection: closed without a response.
        assert_eq!(one_shot(addr, b""), "");
    }

    #[test]
    fn persistent_pipelined_pretty_and_partial() {
        let addr = start(test_config());
        let mut s = connect(addr);
        // Two requests in one packet, then a pretty-printed one split in pieces.
        s.write_all(b"{\"Ping\": 1}{\"Ping\": 2}\n").unwrap();
        let pretty = format!(
            "{{\n  \"Run\": {{\n    \"parameter\": {}\n  }}\n}}\n",
            numbers(&test_parameter())
        );
        let (a, b) = pretty.as_bytes().split_at(pretty.len() / 2);
        s.write_all(a).unwrap();
        s.flush().unwrap();
        thread::sleep(Duration::from_millis(30));
        s.write_all(b).unwrap();
        let mut r = io::BufReader::new(s.try_clone().unwrap());
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        assert_eq!(line, "{\"Pong\":1}\n");
        line.clear();
        r.read_line(&mut line).unwrap();
        assert_eq!(line, "{\"Pong\":2}\n");
        line.clear();
        r.read_line(&mut line).unwrap();
        assert!(parse(&line).get("solution").is_some(), "{line}");
        // An invalid JSON frame gets an error, the connection stays usable.
        s.write_all(b"{\"Ping\": 01}{\"Ping\": 3}").unwrap();
        line.clear();
        r.read_line(&mut line).unwrap();
        assert_eq!(code(&parse(&line)), 1000.0);
        line.clear();
        r.read_line(&mut line).unwrap();
        assert_eq!(line, "{\"Pong\":3}\n");
        // Half-close: the server closes after answering everything.
        s.shutdown(Shutdown::Write).unwrap();
        line.clear();
        assert_eq!(r.read_line(&mut line).unwrap(), 0);
    }

    #[test]
    fn limits_garbage_and_timeouts() {
        let mut config = test_config();
        config.max_request_bytes = 1000;
        config.read_timeout = Duration::from_millis(300);
        let (addr, shared) = start_shared(config);
        // Too large: error 1000, then closed (even though the client keeps the connection
        // open). Each connection ended with an error has given its slot back by the time its
        // client has read the answer and EOF.
        let mut too_large = connect(addr);
        let big = format!("{{\"Run\": {{\"parameter\": [{}0]}}}}", "0,".repeat(2000));
        let _ = too_large.write_all(big.as_bytes());
        let mut out = String::new();
        let _ = too_large.read_to_string(&mut out);
        assert!(out.contains("too large"), "{out}");
        // The message names the limit and how to raise it.
        assert!(
            out.contains("more than 1000 bytes")
                && out.contains("server.max_request_bytes")
                && out.contains("--max-request-bytes"),
            "{out}"
        );
        assert_eq!(active(&shared), 0);
        // Garbage first byte: error, closed.
        let out = one_shot(addr, b"\x00\x01garbage");
        assert!(
            out.contains("0x00") && code(&parse(&out)) == 1000.0,
            "{out}"
        );
        assert_eq!(active(&shared), 0);
        // Bad UTF-8 inside a frame.
        let out = one_shot(addr, b"{\"Ping\": \"\xc3\x28\"}");
        assert!(out.contains("UTF-8"), "{out}");
        // Deep nesting.
        let deep = "[".repeat(500) + &"]".repeat(500);
        let out = one_shot(addr, deep.as_bytes());
        assert!(out.contains("nesting"), "{out}");
        assert_eq!(active(&shared), 0);
        // A stalled client is dropped without an answer: EOF (not the client's own 20 s read
        // timeout, an error), and its slot is free by then.
        let mut s = connect(addr);
        s.write_all(b"{\"Ping\": ").unwrap();
        let mut out = String::new();
        assert!(s.read_to_string(&mut out).is_ok());
        assert_eq!(out, "");
        assert_eq!(active(&shared), 0);
        // The server still works; a client vanishing mid-request does not hurt it.
        drop(connect(addr));
        assert_eq!(one_shot(addr, b"{\"Ping\": 5}"), "{\"Pong\":5}\n");
    }

    #[test]
    fn token_and_busy() {
        let mut config = test_config();
        config.token = Some("s3cret".into());
        config.max_connections = 2;
        let (addr, shared) = start_shared(config);
        // Waits for the server threads to see connections open or close (no timing decides:
        // the bound only ends a hung test).
        let active_becomes = |n: usize| {
            let t0 = Instant::now();
            while active(&shared) != n {
                assert!(
                    t0.elapsed() < Duration::from_secs(60),
                    "{}",
                    active(&shared)
                );
                thread::sleep(Duration::from_millis(1));
            }
        };
        // A refused token closes the connection, its slot given back before the answer.
        let out = one_shot(addr, b"{\"Ping\": 1}");
        assert_eq!(code(&parse(&out)), 4001.0);
        assert_eq!(active(&shared), 0);
        let out = one_shot(addr, b"{\"Ping\": 1, \"token\": \"s3cret\"}");
        assert_eq!(out, "{\"Pong\":1}\n");
        assert_eq!(active(&shared), 0);
        // Two idle connections take both slots; the third is rejected with 4002.
        let a = connect(addr);
        let b = connect(addr);
        active_becomes(2);
        let out = one_shot(addr, b"{\"Ping\": 1, \"token\": \"s3cret\"}");
        assert_eq!(code(&parse(&out)), 4002.0, "{out}");
        // Once the server has seen them close, a new client is served.
        drop((a, b));
        active_becomes(0);
        let out = one_shot(addr, b"{\"Ping\": 9, \"token\": \"s3cret\"}");
        assert_eq!(out, "{\"Pong\":9}\n");
    }

    #[test]
    fn kill_acknowledges_and_stops() {
        let server = Server::bind(test_config()).unwrap();
        let addr = server.local_addr().unwrap();
        let handle = thread::spawn(move || server.run());
        assert_eq!(one_shot(addr, b"{\"Kill\": 1}"), "{\"Killed\":1}\n");
        assert!(handle.join().unwrap().is_ok());
    }

    /// A Kill whose answer cannot be written does not stop the server; one that is answered
    /// does.
    #[test]
    fn kill_stops_only_once_acknowledged() {
        for writable in [false, true] {
            let server = Server::bind(test_config()).unwrap();
            let listener = TcpListener::bind("127.0.0.1:0").unwrap();
            let mut client = connect(listener.local_addr().unwrap());
            client.write_all(b"{\"Kill\": 1}").unwrap();
            let (stream, _) = listener.accept().unwrap();
            if !writable {
                stream.shutdown(Shutdown::Write).unwrap();
            }
            let slot = take_slot(&server.shared, |s| &s.active, 1).unwrap();
            serve_connection(stream, &server.shared, slot);
            let stopped = matches!(server.events.try_recv(), Ok(Event::Kill));
            assert_eq!(stopped, writable);
        }
    }

    /// With every closing slot taken, a last answer is still delivered whole and the
    /// connection ends with EOF and no reset (the unread input is drained, not dropped).
    #[test]
    fn last_answer_is_delivered_without_a_closing_slot() {
        let mut config = test_config();
        config.max_request_bytes = 1000;
        config.max_connections = 1;
        let (addr, shared) = start_shared(config);
        shared.closing.store(CLOSERS_PER_SLOT, Ordering::SeqCst);
        let expected = format!(
            "{{\"type\":\"Error\",\"code\":1000,\"message\":\"{}\"}}\n",
            match too_large(1000) {
                Frame::Fatal(m) => m,
                _ => unreachable!(),
            }
        );
        for _ in 0..20 {
            let mut s = connect(addr);
            let big = format!("{{\"Run\": {{\"parameter\": [{}0]}}}}", "0,".repeat(2000));
            s.write_all(big.as_bytes()).unwrap();
            let mut out = String::new();
            let read = s.read_to_string(&mut out);
            assert!(read.is_ok(), "{read:?} after {out:?}");
            assert_eq!(out, expected);
            assert!(s.take_error().unwrap().is_none(), "reset");
            assert_eq!(shared.closing.load(Ordering::SeqCst), CLOSERS_PER_SLOT);
            // The connection slot is given back once the server has seen this client close
            // (no timing decides: the bound only ends a hung test).
            drop(s);
            let t0 = Instant::now();
            while active(&shared) != 0 {
                assert!(t0.elapsed() < Duration::from_secs(60));
                thread::sleep(Duration::from_millis(1));
            }
        }
        shared.closing.store(0, Ordering::SeqCst);
        assert_eq!(one_shot(addr, b"{\"Ping\": 3}"), "{\"Pong\":3}\n");
    }

    #[test]
    fn poisoned_solver_lock_is_recovered() {
        let server = Server::bind(test_config()).unwrap();
        let shared = Arc::clone(&server.shared);
        let mut out = String::new();
        let mut run = RunRequest::default();
        let text = run_json("");
        let Ok(Request::Run(req)) = protocol::parse_request(text.as_bytes(), None, &mut run) else {
            panic!("not a Run")
        };
        {
            let mut session = lock_session(&shared);
            let result = session.solve_next(req.parameter(), &req.start());
            protocol::encode_run_result(&mut out, &session, &result, false);
        }
        assert!(lock_session(&shared).warm_start().is_some());
        let s2 = Arc::clone(&shared);
        let poisoner = thread::spawn(move || {
            let _guard = s2.session.lock();
            panic!("poison the lock (expected panic message)");
        });
        assert!(poisoner.join().is_err());
        assert!(shared.session.is_poisoned());
        let state = lock_session(&shared);
        assert!(state.warm_start().is_none());
        drop(state);
        assert!(!shared.session.is_poisoned());
    }

    #[test]
    fn config_validation() {
        let mut c = test_config();
        c.max_request_bytes = 0;
        assert!(Server::bind(c).is_err());
        let mut c = test_config();
        c.token = Some(String::new());
        assert!(Server::bind(c).is_err());
        let mut c = test_config();
        c.read_timeout = Duration::from_millis(u64::MAX);
        assert!(Server::bind(c).is_err());
        let mut c = test_config();
        c.max_request_bytes = usize::MAX;
        assert!(Server::bind(c).is_err());
    }
}
