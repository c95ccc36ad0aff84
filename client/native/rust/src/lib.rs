//! The csm service's native client: the `csm_client_*` calls of `csm.h`, over Zenoh.
//!
//! Queries and replies are the documented wire format (the README's "Wire format"): a query is a float64
//! sequence (LEB128 count, then little-endian doubles), a reply `(checksum: string, values: float64
//! sequence...)`. Replies are untrusted: every length is checked against the bytes that are there and
//! against what the query asked for before anything is read, every value must be finite, and values go
//! straight into the caller's buffers only once the whole reply has passed.
//!
//! Which table answers: each server declares a liveliness token `csm/live/<robot>/<dof>/<checksum hex>/<server
//! zid>/<host>-<pid>` (Python's `client.discovery`), and the client follows them as Python's `Client` does.
//! When live servers serve the robot with more than one table, an unpinned client refuses every query
//! (`CSM_EAMBIGUOUS`) and a pinned one asks every server and takes its table's reply. Every reply's checksum
//! is compared with the one `csm_client_checksum` reports, so an answer from another table is never `CSM_OK`.

use std::collections::{BTreeMap, HashMap};
use std::ffi::{c_char, c_int, c_void, CStr};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use zenoh::bytes::{Encoding, ZBytes};
use zenoh::pubsub::Subscriber;
use zenoh::query::{ConsolidationMode, Querier, QueryTarget};
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Config, Session, Wait};

pub const CSM_OK: c_int = 0;
pub const CSM_EINVAL: c_int = 1;
pub const CSM_ENOMEM: c_int = 7;
pub const CSM_ETIMEOUT: c_int = 8;
pub const CSM_ESERVER: c_int = 9;
pub const CSM_ECHECKSUM: c_int = 10;
pub const CSM_ECONNECT: c_int = 11;
pub const CSM_EAMBIGUOUS: c_int = 12;

/// A kind of query: its name, the fields of n it carries per state, and its reply's arrays per state, each
/// array's name and power of n.
type Kind = (&'static str, usize, &'static [(&'static str, u32)]);
/// Every kind of query but info.
const KINDS: [Kind; 7] = [
    ("torque", 3, &[("tau", 1)]),
    ("terms", 1, &[("G", 1), ("J", 2), ("C", 3)]),
    ("inertia", 1, &[("J", 2)]),
    ("gravity", 1, &[("G", 1)]),
    ("coriolis", 2, &[("h", 1)]),
    ("friction", 1, &[("f", 1)]),
    ("accel", 3, &[("qdd", 1)]),
];
/// The queriers' index of the info query, after the seven kinds.
const INFO: usize = KINDS.len();

/// Key prefix of the servers' liveliness tokens.
const LIVE_PREFIX: &str = "csm/live";
/// Tokens followed per robot, at most: beyond them a flood of rogue tokens is counted, not stored.
const MAX_TOKENS: usize = 10_000;
/// The largest query sent, in bytes (the server's default limit is 64 MiB).
const MAX_QUERY: usize = 1 << 31;
/// The largest info reply taken (a table's header as JSON: the PUMA's is 12 KB).
const MAX_INFO: usize = 16 << 20;
/// `sha256:` and 64 hexadecimal digits.
const CHECKSUM_LEN: usize = 71;

struct Error(c_int, String);

type Result<T> = std::result::Result<T, Error>;

/// One server serving one table of the robot, as its liveliness token says.
#[derive(Clone, Debug, PartialEq)]
struct Token {
    dof: usize,
    checksum: String,
    server: String,
    host: String,
}

fn is_digest(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// Whether `s` is a table checksum as servers send it: `sha256:` and 64 lowercase hexadecimal digits.
fn is_checksum(s: &str) -> bool {
    s.len() == CHECKSUM_LEN && s.strip_prefix("sha256:").is_some_and(is_digest)
}

/// The token of `key` for `robot`, or None for anything that is not a well-formed csm token: a dof that is not
/// 1 to 1024 in ASCII digits, a digest that is not 64 lowercase hex digits, a server id that is not a Zenoh id
/// (1 to 32 hex digits), a host that is not 1 to 255 of `A-Z a-z 0-9 _ . -` (what servers write).
fn parse_token(key: &str, robot: &str) -> Option<Token> {
    let mut parts = key.split('/');
    let mut next = || parts.next();
    let (a, b, r) = (next()?, next()?, next()?);
    let (dof, digest, server, host) = (next()?, next()?, next()?, next()?);
    if next().is_some() || format!("{a}/{b}") != LIVE_PREFIX || r != robot {
        return None;
    }
    if dof.is_empty() || dof.len() > 4 || !dof.bytes().all(|c| c.is_ascii_digit()) {
        return None;
    }
    let dof: usize = dof.parse().ok().filter(|d| (1..=1024).contains(d))?;
    let hex = |s: &str| s.bytes().all(|c| c.is_ascii_hexdigit());
    let safe = |s: &str| {
        s.bytes()
            .all(|c| c.is_ascii_alphanumeric() || b"_.-".contains(&c))
    };
    if !is_digest(digest)
        || server.is_empty()
        || server.len() > 32
        || !hex(server)
        || host.is_empty()
        || host.len() > 255
        || !safe(host)
    {
        return None;
    }
    Some(Token {
        dof,
        checksum: format!("sha256:{digest}"),
        server: server.to_owned(),
        host: host.to_owned(),
    })
}

/// The live servers of one robot, from their tokens.
#[derive(Default)]
struct Watch {
    tokens: HashMap<String, Token>,
    /// checksum -> how many live tokens name it
    tables: BTreeMap<String, usize>,
    /// whether any token was ever seen (servers that predate discovery declare none)
    seen: bool,
    /// the last token to go, and when, once none is left
    lost: Option<(Instant, Token)>,
    /// well-formed tokens not followed, past MAX_TOKENS
    ignored: usize,
    /// while the start's liveliness query runs: keys undeclared meanwhile, which its older answers must not
    /// bring back
    gone_while_seeding: Option<std::collections::HashSet<String>>,
}

impl Watch {
    fn put(&mut self, key: &str, t: Token) {
        if self.tokens.contains_key(key) {
            return; // the key names every field: the same token
        }
        if self.tokens.len() >= MAX_TOKENS {
            self.ignored += 1;
            return;
        }
        *self.tables.entry(t.checksum.clone()).or_default() += 1;
        self.tokens.insert(key.to_owned(), t);
        self.seen = true;
    }

    fn delete(&mut self, key: &str) {
        if let Some(gone) = self.gone_while_seeding.as_mut() {
            if gone.len() < MAX_TOKENS {
                gone.insert(key.to_owned());
            }
        }
        if let Some(t) = self.tokens.remove(key) {
            if let Some(n) = self.tables.get_mut(&t.checksum) {
                *n -= 1;
                if *n == 0 {
                    self.tables.remove(&t.checksum);
                }
            }
            if self.tokens.is_empty() {
                self.lost = Some((Instant::now(), t));
            }
        }
    }

    /// The tables and their servers, for a message: at most 4 tables of 3 servers each are named.
    fn listing(&self) -> String {
        let mut by_table: BTreeMap<&str, Vec<&Token>> = BTreeMap::new();
        for t in self.tokens.values() {
            by_table.entry(&t.checksum).or_default().push(t);
        }
        let mut parts = Vec::new();
        for (checksum, mut servers) in by_table.into_iter().take(4) {
            servers.sort_by(|a, b| (&a.server, &a.host).cmp(&(&b.server, &b.host)));
            let mut names: Vec<String> = servers
                .iter()
                .take(3)
                .map(|t| format!("{} on {}", &t.server[..t.server.len().min(8)], t.host))
                .collect();
            if servers.len() > 3 {
                names.push(format!("{} more", servers.len() - 3));
            }
            parts.push(format!("{checksum} (server {})", names.join(", ")));
        }
        if self.tables.len() > 4 {
            parts.push(format!("{} more tables", self.tables.len() - 4));
        }
        parts.join("; ")
    }
}

/// The watch, shared with the liveliness subscriber's callback (on Zenoh's threads).
struct Shared {
    robot: String,
    watch: Mutex<Watch>,
    changed: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Watch> {
        self.watch.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// One token event; `seed`: an answer of the start's liveliness query, not an event.
    fn update(&self, key: &str, kind: SampleKind, seed: bool) {
        let Some(t) = parse_token(key, &self.robot) else {
            return;
        };
        let mut w = self.lock();
        match kind {
            SampleKind::Put
                if seed
                    && w.gone_while_seeding
                        .as_ref()
                        .is_some_and(|g| g.contains(key)) => {}
            SampleKind::Put => w.put(key, t),
            SampleKind::Delete => w.delete(key),
        }
        drop(w);
        self.changed.notify_all();
    }
}

/// One query: its kind (an index of KINDS, or INFO), its payload and rigid parameter, and the most bytes an
/// answer to it can have.
struct Ask {
    kind: usize,
    payload: Option<ZBytes>,
    rigid: bool,
    max_len: usize,
}

/// How a query goes out: to the nearest server, or to every server (pinned, with several tables live).
#[derive(Clone, Copy, PartialEq)]
enum Route {
    One,
    All,
}

/// libcsm's `csm_table_torque` and `csm_table_rigid_torque` (csm.h's `csm_torque_fn`): the table is opaque here.
type TorqueFn = unsafe extern "C" fn(
    *const c_void,
    usize,
    *const f64,
    *const f64,
    *const f64,
    *mut f64,
    *mut c_char,
    usize,
) -> c_int;

/// The deadline of torque calls, and the caller's libcsm table that answers when the server does not in time.
struct Local {
    deadline: Duration,
    table: *const c_void,
    checksum: String,
    torque: TorqueFn,
    rigid_torque: TorqueFn,
    /// the inputs, copied: the caller's outputs may share their memory, which libcsm refuses
    inputs: Vec<f64>,
}

/// Which answered: the server, the local table, of which late (no reply by the deadline) and missing.
const SERVER: usize = 0;
const LOCAL: usize = 1;
const LATE: usize = 2;
const MISSING: usize = 3;

/// One session to the csm service of one robot.
pub struct CsmClient {
    session: Session,
    robot: String,
    timeout: f64,
    /// the seven kinds, then info: to the nearest server, and to every server
    queriers: Vec<Querier<'static>>,
    all: Vec<Querier<'static>>,
    shared: Arc<Shared>,
    watch: Option<Subscriber<()>>,
    pinned: Option<String>,
    dof: usize,
    /// the table of the replies taken, NUL-terminated; csm_client_checksum points here, so it never moves
    checksum: [u8; CHECKSUM_LEN + 1],
    local: Option<Local>,
    answers: [u64; 4],
    last_local: c_int,
}

/// Append a float64 sequence: LEB128 count, then the values little-endian (zenoh-ext's layout).
fn put_floats(out: &mut Vec<u8>, values: impl ExactSizeIterator<Item = f64>) {
    let mut n = values.len() as u64;
    loop {
        let byte = (n & 0x7f) as u8;
        n >>= 7;
        if n == 0 {
            out.push(byte);
            break;
        }
        out.push(byte | 0x80);
    }
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// Read a LEB128 count at `*pos`, checking it against the bytes left: never trust a count before the data.
fn get_count(buf: &[u8], pos: &mut usize, item: usize, what: &str) -> Result<usize> {
    let mut n: u64 = 0;
    for shift in (0..64).step_by(7) {
        let byte = *buf.get(*pos).ok_or_else(|| {
            Error(
                CSM_ESERVER,
                format!("reply ends inside the count of {what}"),
            )
        })?;
        *pos += 1;
        n |= ((byte & 0x7f) as u64) << shift;
        if byte & 0x80 == 0 {
            let left = (buf.len() - *pos) as u64;
            if n > left / item as u64 {
                return Err(Error(
                    CSM_ESERVER,
                    format!("reply says {what} has {n} items, but only {left} bytes follow"),
                ));
            }
            return Ok(n as usize);
        }
    }
    Err(Error(
        CSM_ESERVER,
        format!("reply has an overlong count for {what}"),
    ))
}

/// The checksum a binary reply starts with, and where its arrays begin.
fn reply_checksum(buf: &[u8]) -> Result<(&str, usize)> {
    let mut pos = 0;
    let len = get_count(buf, &mut pos, 1, "the checksum")?;
    let checksum = std::str::from_utf8(&buf[pos..pos + len])
        .map_err(|_| Error(CSM_ESERVER, "reply checksum is not UTF-8".into()))?;
    Ok((checksum, pos + len))
}

/// Whether a reply body of query `kind` (binary, or JSON for info) says it comes from table `checksum`.
fn from_table(kind: usize, body: &[u8], checksum: &str) -> bool {
    if kind == INFO {
        return serde_json::from_slice::<serde_json::Value>(body)
            .ok()
            .and_then(|doc| doc.get("checksum")?.as_str().map(|c| c == checksum))
            .unwrap_or(false);
    }
    reply_checksum(body).is_ok_and(|(c, _)| c == checksum)
}

/// One array a reply must hold: its name, values per state (to name a bad one), length, and where it goes
/// (None: checked, not kept).
struct Part<'a> {
    name: &'static str,
    per_state: usize,
    len: usize,
    out: Option<&'a mut [f64]>,
}

/// Where each part's values start in a reply whose arrays begin at `pos`, after checking every count
/// against what is expected and the bytes that are there.
fn layout(buf: &[u8], mut pos: usize, parts: &[Part]) -> Result<Vec<usize>> {
    let mut starts = Vec::with_capacity(parts.len());
    for (k, part) in parts.iter().enumerate() {
        let what = format!("array {k} ({})", part.name);
        let n = get_count(buf, &mut pos, 8, &what)?;
        if n != part.len {
            return Err(Error(
                CSM_ESERVER,
                format!("reply {what} has {n} values, expected {}", part.len),
            ));
        }
        starts.push(pos);
        pos += 8 * n;
    }
    if pos != buf.len() {
        return Err(Error(
            CSM_ESERVER,
            format!(
                "{} unexpected bytes at the end of the reply",
                buf.len() - pos
            ),
        ));
    }
    Ok(starts)
}

fn value_at(buf: &[u8], at: usize) -> f64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&buf[at..at + 8]);
    f64::from_le_bytes(b)
}

/// Refuse a reply holding a value that is not finite (a faulty server's NaN or infinity), naming it.
fn check_finite(
    buf: &[u8],
    starts: &[usize],
    parts: &[Part],
    kind: &str,
    robot: &str,
) -> Result<()> {
    for (part, &start) in parts.iter().zip(starts) {
        let Some(i) = (0..part.len).find(|i| !value_at(buf, start + 8 * i).is_finite()) else {
            continue;
        };
        let at = match i.checked_div(part.per_state) {
            None => format!("{}[{i}]", part.name), // not per state (a terms reply's drives)
            Some(s) => format!("{}[{s}][{}]", part.name, i % part.per_state),
        };
        return Err(Error(
            CSM_ESERVER,
            format!(
                "{kind} reply from csm/{robot} has a non-finite value: {at} is {}, expected a finite number",
                value_at(buf, start + 8 * i)
            ),
        ));
    }
    Ok(())
}

/// Write each part that has somewhere to go (once the whole reply has passed).
fn write_values(buf: &[u8], starts: &[usize], parts: &mut [Part]) {
    for (part, &start) in parts.iter_mut().zip(starts) {
        if let Some(out) = part.out.as_deref_mut() {
            for (i, v) in out.iter_mut().enumerate() {
                *v = value_at(buf, start + 8 * i);
            }
        }
    }
}

/// A message from the network, fit to show: control and bidirectional-formatting characters escaped, and at
/// most `max` characters.
fn printable(s: &str, max: usize) -> String {
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i == max {
            out.push_str("...");
            break;
        }
        let bidi = matches!(c, '\u{061c}' | '\u{200e}' | '\u{200f}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}');
        if c.is_control() || bidi {
            out.push_str(&format!("\\u{{{:04x}}}", c as u32));
        } else {
            out.push(c);
        }
    }
    out
}

fn cstr<'a>(p: *const c_char, what: &str) -> Result<Option<&'a str>> {
    if p.is_null() {
        return Ok(None);
    }
    unsafe { CStr::from_ptr(p) }
        .to_str()
        .map(Some)
        .map_err(|_| Error(CSM_EINVAL, format!("{what} is not UTF-8")))
}

fn write_err(err: *mut c_char, err_len: usize, msg: &str) {
    if err.is_null() || err_len == 0 {
        return;
    }
    let bytes = msg.as_bytes();
    let mut n = bytes.len().min(err_len - 1);
    while n > 0 && !msg.is_char_boundary(n) {
        n -= 1;
    }
    unsafe {
        std::ptr::copy_nonoverlapping(bytes.as_ptr(), err as *mut u8, n);
        *err.add(n) = 0;
    }
}

fn zerr(code: c_int, what: &str) -> impl Fn(zenoh::Error) -> Error + '_ {
    move |e| {
        // zenoh's errors end with " at <its source file>.rs:<line>.": a path on the machine that built the library
        let mut text = e.to_string();
        if let Some(i) = text.rfind(" at ").filter(|&i| text[i..].contains(".rs:")) {
            text.truncate(i);
        }
        Error(code, format!("{what}: {}", text.trim_end()))
    }
}

fn kind_name(kind: usize) -> &'static str {
    KINDS.get(kind).map_or("info", |k| k.0)
}

impl CsmClient {
    fn open(
        robot: &str,
        endpoint: Option<&str>,
        config: Option<&str>,
        mode: Option<&str>,
        pinned: Option<&str>,
        timeout: f64,
    ) -> Result<Box<Self>> {
        if !(timeout > 0.0 && timeout.is_finite() && timeout <= 86_400.0) {
            return Err(Error(
                CSM_EINVAL,
                format!(
                    "timeout {timeout} s, expected a positive number of seconds, at most a day"
                ),
            ));
        }
        let valid = |c: char| c.is_ascii_alphanumeric() || "_.-".contains(c);
        if robot.is_empty()
            || robot.len() > 128
            || !robot.chars().all(valid)
            || robot.starts_with(['.', '-'])
        {
            return Err(Error(
                CSM_EINVAL,
                format!("robot name {robot:?} is not one key-expression chunk: 1 to 128 of A-Z a-z 0-9 _ . -"),
            ));
        }
        if let Some(p) = pinned.filter(|p| !is_checksum(p)) {
            return Err(Error(
                CSM_EINVAL,
                format!(
                    "checksum {:?}, expected sha256: and 64 lowercase hexadecimal digits",
                    printable(p, 80)
                ),
            ));
        }
        let mut conf = match config {
            Some(path) => Config::from_file(path)
                .map_err(zerr(CSM_ECONNECT, &format!("Zenoh configuration {path}")))?,
            None => {
                let mut c = Config::default();
                c.insert_json5("scouting/multicast/enabled", "false")
                    .map_err(zerr(CSM_ECONNECT, "Zenoh configuration"))?;
                c
            }
        };
        let mode = mode.or(if config.is_none() {
            Some("client")
        } else {
            None
        });
        if let Some(m) = mode {
            if m != "client" && m != "peer" {
                return Err(Error(
                    CSM_EINVAL,
                    format!("mode {m:?}, expected \"client\" or \"peer\""),
                ));
            }
            conf.insert_json5("mode", &format!("\"{m}\""))
                .map_err(zerr(CSM_ECONNECT, "Zenoh mode"))?;
        }
        if let Some(e) = endpoint {
            let list = serde_json::to_string(&[e]).unwrap_or_default();
            conf.insert_json5("connect/endpoints", &list)
                .map_err(zerr(CSM_ECONNECT, &format!("endpoint {e:?}")))?;
        }
        let session = zenoh::open(conf)
            .wait()
            .map_err(zerr(CSM_ECONNECT, "cannot open Zenoh session"))?;
        let t = Duration::from_secs_f64(timeout);
        let declare = |kind: &str, all: bool| {
            let mut q = session
                .declare_querier(format!("csm/{robot}/{kind}"))
                .timeout(t);
            if all {
                // every server's reply, not the latest one
                q = q
                    .target(QueryTarget::All)
                    .consolidation(ConsolidationMode::None);
            }
            q.wait()
                .map_err(zerr(CSM_ECONNECT, "cannot declare querier"))
        };
        let (mut queriers, mut all) = (Vec::new(), Vec::new());
        for kind in KINDS.iter().map(|k| k.0).chain(["info"]) {
            queriers.push(declare(kind, false)?);
            all.push(declare(kind, true)?);
        }
        let shared = Arc::new(Shared {
            robot: robot.to_owned(),
            watch: Mutex::new(Watch::default()),
            changed: Condvar::new(),
        });
        let tokens = format!("{LIVE_PREFIX}/{robot}/**");
        let on_token = shared.clone();
        let watch = session
            .liveliness()
            .declare_subscriber(tokens.as_str())
            .history(true)
            .callback(move |s: Sample| on_token.update(s.key_expr().as_str(), s.kind(), false))
            .wait()
            .map_err(zerr(CSM_ECONNECT, "cannot follow the servers' tokens"))?;
        let mut c = Box::new(CsmClient {
            session,
            robot: robot.to_owned(),
            timeout,
            queriers,
            all,
            shared,
            watch: Some(watch),
            pinned: pinned.map(str::to_owned),
            dof: 0,
            checksum: [0; CHECKSUM_LEN + 1],
            local: None,
            answers: [0; 4],
            last_local: -1,
        });
        c.await_server(INFO)?;
        // The subscriber's history arrives in its own time; one liveliness query makes the start certain.
        c.shared.lock().gone_while_seeding = Some(Default::default());
        if let Ok(replies) = c
            .session
            .liveliness()
            .get(tokens.as_str())
            .timeout(t)
            .wait()
        {
            while let Ok(reply) = replies.recv() {
                if let Ok(sample) = reply.result() {
                    c.shared
                        .update(sample.key_expr().as_str(), SampleKind::Put, true);
                }
            }
        }
        c.shared.lock().gone_while_seeding = None;
        let doc = c.info_json()?;
        let dof = doc["dof"].as_u64().filter(|&d| (1..=1024).contains(&d));
        let checksum = doc["checksum"].as_str().filter(|s| is_checksum(s));
        let (Some(dof), Some(checksum)) = (dof, checksum) else {
            return Err(Error(
                CSM_ESERVER,
                format!("malformed info reply from csm/{robot}: no dof of 1 to 1024, or no checksum sha256:<64 hex>"),
            ));
        };
        if let Some(p) = &c.pinned {
            if p != checksum {
                return Err(Error(
                    CSM_ECHECKSUM,
                    format!("csm/{robot} answered from table {checksum}, expected the pinned {p}"),
                ));
            }
        } else {
            let w = c.shared.lock();
            if !w.tokens.is_empty() && !w.tables.contains_key(checksum) {
                return Err(Error(
                    CSM_ECHECKSUM,
                    format!(
                        "csm/{robot} answered from table {checksum}, which no live server's token names ({}): a \
                         server that declares none answers for this robot",
                        w.listing()
                    ),
                ));
            }
        }
        c.dof = dof as usize;
        c.set_checksum(checksum);
        Ok(c)
    }

    fn checksum(&self) -> &str {
        std::str::from_utf8(&self.checksum[..CHECKSUM_LEN]).unwrap_or("")
    }

    fn set_checksum(&mut self, checksum: &str) {
        self.checksum[..CHECKSUM_LEN].copy_from_slice(checksum.as_bytes());
        self.checksum[CHECKSUM_LEN] = 0;
    }

    /// Wait up to the timeout for a queryable on the key of query `kind`: a session's routes take a moment.
    fn await_server(&self, kind: usize) -> Result<()> {
        let deadline = Instant::now() + Duration::from_secs_f64(self.timeout);
        loop {
            let matching = self.queriers[kind]
                .matching_status()
                .wait()
                .map(|m| m.matching())
                .unwrap_or(true);
            if matching {
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(Error(
                    CSM_ETIMEOUT,
                    format!(
                        "no csm server for csm/{}/{} reachable within {} s",
                        self.robot,
                        kind_name(kind),
                        self.timeout
                    ),
                ));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// How to send a query, from the servers' tokens, and the table its reply must come from: refused when the
    /// robot is served with several tables and nothing is pinned; to every server when something is. An
    /// unpinned client expects the one table the tokens name, if they name any. When every server that
    /// declared a token has gone, wait up to the timeout for one, or say which left.
    fn route(&self, kind: usize) -> Result<(Route, Option<String>)> {
        let mut w = self.shared.lock();
        if w.seen && w.tokens.is_empty() {
            let t = Duration::from_secs_f64(self.timeout);
            w = self
                .shared
                .changed
                .wait_timeout_while(w, t, |w| w.tokens.is_empty())
                .unwrap_or_else(|e| e.into_inner())
                .0;
            if w.tokens.is_empty() {
                let who = w.lost.as_ref().map_or(String::new(), |(when, t)| {
                    format!(
                        "; the last, {} on {}, went away {:.2} s ago",
                        &t.server[..t.server.len().min(8)],
                        t.host,
                        when.elapsed().as_secs_f64()
                    )
                });
                return Err(Error(
                    CSM_ETIMEOUT,
                    format!(
                        "no csm server for csm/{}/{} within {} s{who}",
                        self.robot,
                        kind_name(kind),
                        self.timeout
                    ),
                ));
            }
        }
        if let Some(p) = &self.pinned {
            let route = if w.tables.len() < 2 {
                Route::One
            } else {
                Route::All
            };
            return Ok((route, Some(p.clone())));
        }
        if w.tables.len() < 2 {
            return Ok((Route::One, w.tables.keys().next().cloned()));
        }
        Err(Error(
            CSM_EAMBIGUOUS,
            format!(
                "robot {:?} is served with {} tables: {}. Answers could come from either; pin one (the checksum \
                 of csm_client_open_ex), or stop the server of the other",
                self.robot,
                w.tables.len(),
                w.listing()
            ),
        ))
    }

    fn no_reply(&self, kind: usize, zenoh_says: Option<String>) -> Error {
        let reachable = self.queriers[kind]
            .matching_status()
            .wait()
            .map(|m| m.matching())
            .unwrap_or(true);
        let why = if reachable {
            "no reply"
        } else {
            "no csm server reachable"
        };
        let said = zenoh_says.map_or(String::new(), |s| {
            format!(" (Zenoh: {})", printable(&s, 200))
        });
        Error(
            CSM_ETIMEOUT,
            format!(
                "{why} for csm/{}/{} within {} s{said}",
                self.robot,
                kind_name(kind),
                self.timeout
            ),
        )
    }

    /// Send one query on `querier`; its replies come back through the channel.
    fn send(
        &self,
        querier: &Querier<'static>,
        ask: &Ask,
    ) -> Result<zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>> {
        let mut get = querier.get();
        if let Some(p) = &ask.payload {
            get = get.payload(p.clone()).encoding(Encoding::ZENOH_SERIALIZED);
        }
        if ask.rigid {
            get = get.parameters("rigid=true");
        }
        get.wait().map_err(zerr(CSM_ESERVER, "query failed"))
    }

    /// The text of an error reply, and whether a csm server sent it (its messages start with "csm "); any
    /// other is Zenoh's own, such as the `Timeout` of a query that got no reply in time.
    fn error_text(e: &zenoh::query::ReplyError) -> (String, bool) {
        let text = e
            .payload()
            .try_to_string()
            .map(|s| s.into_owned())
            .unwrap_or_else(|_| "an error reply that is not UTF-8".into());
        let from_server = text.starts_with("csm ");
        (text, from_server)
    }

    /// A reply's bytes, unless it is larger than any answer to the query can be (refused before any copy).
    fn body(&self, ask: &Ask, sample: &Sample) -> Result<Vec<u8>> {
        let len = sample.payload().len();
        if len > ask.max_len {
            return Err(Error(
                CSM_ESERVER,
                format!(
                    "{} reply from csm/{} is {len} bytes, more than the {} an answer to this query can take",
                    kind_name(ask.kind),
                    self.robot,
                    ask.max_len
                ),
            ));
        }
        Ok(sample.payload().to_bytes().into_owned())
    }

    /// One query to the nearest server: its reply's bytes.
    fn ask_one(&self, ask: &Ask) -> Result<Vec<u8>> {
        let replies = self.send(&self.queriers[ask.kind], ask)?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(sample) => self.body(ask, sample),
                Err(e) => match Self::error_text(e) {
                    (text, true) => Err(Error(CSM_ESERVER, printable(&text, 2000))),
                    (text, false) => Err(self.no_reply(ask.kind, Some(text))),
                },
            },
            Err(_) => Err(self.no_reply(ask.kind, None)),
        }
    }

    /// One query to the nearest server, waiting until `by`: its reply's bytes, or `Err(LATE or MISSING)` for the
    /// local table to answer. A csm server's refusal is the outer error, as without a deadline.
    fn ask_one_by(&self, ask: &Ask, by: Instant) -> Result<std::result::Result<Vec<u8>, usize>> {
        let Ok(replies) = self.send(&self.queriers[ask.kind], ask) else {
            return Ok(Err(MISSING));
        };
        // a reply after `by` goes to a channel that is dropped here: no one waits for it
        match replies.recv_deadline(by) {
            Ok(Some(reply)) => match reply.result() {
                Ok(sample) => self.body(ask, sample).map(Ok),
                Err(e) => match Self::error_text(e) {
                    (text, true) => Err(Error(CSM_ESERVER, printable(&text, 2000))),
                    (_, false) => Ok(Err(MISSING)),
                },
            },
            Ok(None) => Ok(Err(LATE)),
            Err(_) => Ok(Err(MISSING)),
        }
    }

    /// The torque of `batch` states from the local table, the inputs copied first (outputs may alias them).
    fn answer_locally(
        &mut self,
        batch: usize,
        inputs: &[*const f64],
        tau: *mut f64,
        rigid: bool,
    ) -> Result<()> {
        let n = self.dof;
        let local = self.local.as_mut().expect("a deadline's table");
        local.inputs.clear();
        for &p in inputs {
            local
                .inputs
                .extend_from_slice(unsafe { std::slice::from_raw_parts(p, batch * n) });
        }
        let m = batch * n;
        let (q, rest) = local.inputs.split_at(m);
        let (qd, qdd) = rest.split_at(m);
        let f = if rigid {
            local.rigid_torque
        } else {
            local.torque
        };
        let mut err = [0 as c_char; 512];
        let rc = unsafe {
            f(
                local.table,
                batch,
                q.as_ptr(),
                qd.as_ptr(),
                qdd.as_ptr(),
                tau,
                err.as_mut_ptr(),
                err.len(),
            )
        };
        if rc != CSM_OK {
            let msg = unsafe { CStr::from_ptr(err.as_ptr()) }.to_string_lossy();
            return Err(Error(rc, format!("the local table: {msg}")));
        }
        Ok(())
    }

    /// Set or clear the deadline (see csm.h's csm_client_set_local).
    #[allow(clippy::too_many_arguments)]
    fn set_local(
        &mut self,
        deadline: f64,
        table: *const c_void,
        checksum: Option<&str>,
        dof: c_int,
        torque: Option<TorqueFn>,
        rigid_torque: Option<TorqueFn>,
    ) -> Result<()> {
        if table.is_null() && deadline == 0.0 {
            self.local = None;
            return Ok(());
        }
        if !(deadline > 0.0 && deadline <= self.timeout) {
            return Err(Error(
                CSM_EINVAL,
                format!(
                    "deadline {deadline} s, expected more than 0 and at most the client's timeout, {} s (0 with \
                     no table turns it off)",
                    self.timeout
                ),
            ));
        }
        let (Some(torque), Some(rigid_torque)) = (torque, rigid_torque) else {
            return Err(Error(
                CSM_EINVAL,
                "the torque calls are NULL, expected csm_table_torque and csm_table_rigid_torque"
                    .into(),
            ));
        };
        if table.is_null() {
            return Err(Error(
                CSM_EINVAL,
                "the table is NULL, expected an open csm_table of the server's table".into(),
            ));
        }
        let Some(checksum) = checksum else {
            return Err(Error(
                CSM_ECHECKSUM,
                format!(
                    "the local table's header states no checksum, so it cannot be shown to be the server's {}",
                    self.checksum()
                ),
            ));
        };
        if checksum != self.checksum() {
            return Err(Error(
                CSM_ECHECKSUM,
                format!(
                    "the local table is {checksum}, but csm/{} answers from {}: a deadline answers from the \
                     server's table or not at all",
                    self.robot,
                    self.checksum()
                ),
            ));
        }
        if usize::try_from(dof).ok() != Some(self.dof) {
            return Err(Error(
                CSM_EINVAL,
                format!(
                    "the local table has {dof} joints, the server's {}",
                    self.dof
                ),
            ));
        }
        self.local = Some(Local {
            deadline: Duration::from_secs_f64(deadline),
            table,
            checksum: checksum.to_owned(),
            torque,
            rigid_torque,
            inputs: Vec::new(),
        });
        self.answers = [0; 4];
        self.last_local = -1;
        Ok(())
    }

    /// One query to every server: the first reply from table `want`. Failing that, a csm server's error (the
    /// server of `want` may have refused the query), or another table's reply, for the caller to name the
    /// mismatch.
    fn ask_all(&self, ask: &Ask, want: &str) -> Result<Vec<u8>> {
        let replies = self.send(&self.all[ask.kind], ask)?;
        let (mut other, mut refused, mut zenoh_says) = (None, None, None);
        while let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => match self.body(ask, sample) {
                    Ok(body) if from_table(ask.kind, &body, want) => return Ok(body),
                    Ok(body) => {
                        other.get_or_insert(Ok(body));
                    }
                    Err(e) => {
                        other.get_or_insert(Err(e));
                    }
                },
                Err(e) => match Self::error_text(e) {
                    (text, true) => {
                        refused.get_or_insert(text);
                    }
                    (text, false) => {
                        zenoh_says = Some(text);
                        break; // the query timed out: nothing follows
                    }
                },
            }
        }
        if let Some(text) = refused {
            return Err(Error(CSM_ESERVER, printable(&text, 2000)));
        }
        other.unwrap_or_else(|| Err(self.no_reply(ask.kind, zenoh_says)))
    }

    /// The reply to a query that the client takes (not yet checked beyond its table).
    fn exchange(&self, ask: Ask) -> Result<Vec<u8>> {
        let (route, want) = self.route(ask.kind)?;
        match (route, want) {
            (Route::All, Some(want)) => self.ask_all(&ask, &want),
            (_, None) => self.ask_one(&ask),
            (_, Some(want)) => match self.ask_one(&ask) {
                Ok(body) if from_table(ask.kind, &body, &want) => Ok(body),
                // Another table answered, or a server refused the query: the nearest may be a server without
                // a token (a rogue queryable), or a new token is on its way. Ask every server: the table's own
                // answer is taken, or its own refusal.
                Ok(body) => match self.ask_all(&ask, &want) {
                    Err(Error(CSM_ETIMEOUT, _)) => Ok(body),
                    got => got,
                },
                Err(first @ Error(CSM_ESERVER, _)) => match self.ask_all(&ask, &want) {
                    Err(Error(CSM_ETIMEOUT, _)) => Err(first),
                    got => got,
                },
                Err(e) => Err(e),
            },
        }
    }

    fn info_json(&self) -> Result<serde_json::Value> {
        let raw = self.exchange(Ask {
            kind: INFO,
            payload: None,
            rigid: false,
            max_len: MAX_INFO,
        })?;
        serde_json::from_slice(&raw).map_err(|e| {
            Error(
                CSM_ESERVER,
                format!("malformed info reply from csm/{}: {e}", self.robot),
            )
        })
    }

    /// A reply's table against the one this client reports. A pinned client refuses any other. An unpinned
    /// one takes only a table that a live server's token names (while servers declare tokens): a reply from
    /// another is refused, even one from the table it reports once the tokens have moved on. A reply from a
    /// new table that the tokens name (a reload, or a restart onto another file) is refused too, and from then
    /// on the client reports the new table, if that reply passed every other check (`fault` says why it did
    /// not).
    fn check_table(&mut self, kind: &str, got: &str, fault: Option<&str>) -> Result<()> {
        let robot = self.robot.clone();
        if let Some(p) = &self.pinned {
            if got == p {
                return Ok(());
            }
        } else {
            let w = self.shared.lock();
            if !w.tokens.is_empty() && !w.tables.contains_key(got) && is_checksum(got) {
                return Err(Error(
                    CSM_ECHECKSUM,
                    format!(
                        "csm/{robot}/{kind} answered from table {got}, which no live server's token names ({}): \
                         a server that declares none answers for this robot; this reply is refused",
                        w.listing()
                    ),
                ));
            }
            drop(w);
            if got == self.checksum() {
                return Ok(());
            }
        }
        if !is_checksum(got) {
            // not a table's name at all: a malformed reply, named by its first fault
            let msg = fault.map(str::to_owned).unwrap_or_else(|| {
                format!(
                    "{kind} reply from csm/{robot} names table {:?}, expected sha256: and 64 hexadecimal digits",
                    printable(got, 80)
                )
            });
            return Err(Error(CSM_ESERVER, msg));
        }
        let old = self.checksum().to_owned();
        if let Some(p) = &self.pinned {
            return Err(Error(
                CSM_ECHECKSUM,
                format!("csm/{robot}/{kind} answered from table {got}, expected the pinned {p}"),
            ));
        }
        if let Some(fault) = fault {
            return Err(Error(
                CSM_ECHECKSUM,
                format!("csm/{robot}/{kind} answered from table {got}, not {old}, and its reply is refused: {fault}"),
            ));
        }
        self.set_checksum(got);
        Err(Error(
            CSM_ECHECKSUM,
            format!(
                "csm/{robot}/{kind} answered from table {got}, not {old} (a reload, or another server): this \
                 reply is refused, and csm_client_checksum() names the new table from now on; pin a checksum \
                 to refuse every other table"
            ),
        ))
    }

    /// Query `kind` for `batch` states whose fields are `inputs`, and decode the reply into `outs`.
    fn call(
        &mut self,
        kind: usize,
        batch: usize,
        inputs: &[*const f64],
        outs: &mut [*mut f64],
        rigid: bool,
    ) -> Result<()> {
        let (name, fields, arrays) = KINDS[kind];
        let n = self.dof;
        if batch == 0 {
            return Ok(());
        }
        let bytes = batch.checked_mul(n * fields * 8).filter(|&b| b < MAX_QUERY);
        let Some(bytes) = bytes else {
            return Err(Error(
                CSM_EINVAL,
                format!(
                    "batch of {batch} states, expected at most {} ({} GiB of query)",
                    MAX_QUERY / (n * fields * 8) - 1,
                    MAX_QUERY >> 30
                ),
            ));
        };
        let mut ins = Vec::with_capacity(fields);
        for (k, &p) in inputs.iter().enumerate() {
            if p.is_null() {
                return Err(Error(CSM_EINVAL, format!("input {k} is NULL")));
            }
            ins.push(unsafe { std::slice::from_raw_parts(p, batch * n) });
        }
        for x in &ins {
            if let Some(i) = x.iter().position(|v| !v.is_finite()) {
                return Err(Error(
                    CSM_EINVAL,
                    format!(
                        "input [{}, {}] is {}, expected a finite number",
                        i / n,
                        i % n,
                        x[i]
                    ),
                ));
            }
        }
        let mut query = Vec::new();
        query.try_reserve_exact(10 + bytes).map_err(|_| {
            Error(
                CSM_ENOMEM,
                format!("no memory for a query of {bytes} bytes"),
            )
        })?;
        // state after state, each its fields in order
        let values = (0..batch).flat_map(|s| {
            ins.iter()
                .flat_map(move |x| x[s * n..(s + 1) * n].iter().copied())
        });
        put_floats(&mut query, ExactIter(values, batch * n * fields));
        drop(ins); // the inputs are read whole before any output is made, so they may share memory
                   // outputs the caller does not want (NULL), and a terms reply's drives, are checked, not kept
        let mut parts: Vec<Part> = Vec::with_capacity(arrays.len() + 1);
        for (k, &(array, power)) in arrays.iter().enumerate() {
            let per_state = n.pow(power);
            let len = batch * per_state;
            let out = (!outs[k].is_null())
                .then(|| unsafe { std::slice::from_raw_parts_mut(outs[k], len) });
            parts.push(Part {
                name: array,
                per_state,
                len,
                out,
            });
        }
        if name == "terms" {
            parts.push(Part {
                name: "drives",
                per_state: 0,
                len: 4 * n,
                out: None,
            });
        }
        // the checksum (a one-byte count and 71 bytes), then each array: a count of at most 10 bytes, the values
        let max_len = 1 + CHECKSUM_LEN + parts.iter().map(|p| 10 + 8 * p.len).sum::<usize>();
        let ask = Ask {
            kind,
            payload: Some(ZBytes::from(query)),
            rigid,
            max_len,
        };
        // With a deadline, a torque query goes to the nearest server while the tokens name the local table alone,
        // or none (every server gone: not waited for, the local table answers), and the local table answers what
        // is not back in time
        let by = match &self.local {
            Some(l) if kind == 0 && l.checksum == self.checksum() => {
                let w = self.shared.lock();
                let one = match w.tables.len() {
                    0 => true,
                    1 => w.tables.contains_key(&l.checksum),
                    _ => false,
                };
                one.then(|| Instant::now() + l.deadline)
            }
            _ => None,
        };
        let raw = match by {
            Some(by) => match self.ask_one_by(&ask, by)? {
                Ok(raw) => {
                    self.answers[SERVER] += 1;
                    self.last_local = 0;
                    raw
                }
                Err(why) => {
                    self.answer_locally(batch, inputs, outs[0], rigid)?;
                    self.answers[LOCAL] += 1;
                    self.answers[why] += 1;
                    self.last_local = 1;
                    return Ok(());
                }
            },
            None => {
                let raw = self.exchange(ask)?;
                if kind == 0 && self.local.is_some() {
                    self.answers[SERVER] += 1;
                    self.last_local = 0;
                }
                raw
            }
        };
        let (checksum, pos) = reply_checksum(&raw)?;
        let checked = layout(&raw, pos, &parts).and_then(|starts| {
            check_finite(&raw, &starts, &parts, name, &self.robot)?;
            Ok(starts)
        });
        // the table first: another table's reply is named as such, however it is malformed
        let fault = checked.as_ref().err().map(|e| e.1.as_str());
        self.check_table(name, checksum, fault)?;
        let starts = checked?;
        write_values(&raw, &starts, &mut parts);
        Ok(())
    }
}

/// An iterator of known length (the states' values, in order).
struct ExactIter<I>(I, usize);
impl<I: Iterator<Item = f64>> Iterator for ExactIter<I> {
    type Item = f64;
    fn next(&mut self) -> Option<f64> {
        self.0.next()
    }
    fn size_hint(&self) -> (usize, Option<usize>) {
        (self.1, Some(self.1))
    }
}
impl<I: Iterator<Item = f64>> ExactSizeIterator for ExactIter<I> {}

fn finish(r: Result<()>, err: *mut c_char, err_len: usize) -> c_int {
    match r {
        Ok(()) => CSM_OK,
        Err(Error(code, msg)) => {
            write_err(err, err_len, &msg);
            code
        }
    }
}

/// # Safety
/// Strings are NUL-terminated or NULL; out is a valid pointer; err holds err_len bytes or is NULL.
#[no_mangle]
pub unsafe extern "C" fn csm_client_connect(
    robot: *const c_char,
    endpoint: *const c_char,
    zenoh_config_or_null: *const c_char,
    mode: *const c_char,
    checksum: *const c_char,
    timeout_s: f64,
    out: *mut *mut CsmClient,
    err: *mut c_char,
    err_len: usize,
) -> c_int {
    let opened = (|| {
        if out.is_null() {
            return Err(Error(CSM_EINVAL, "out is NULL".into()));
        }
        let robot =
            cstr(robot, "robot")?.ok_or_else(|| Error(CSM_EINVAL, "robot is NULL".into()))?;
        CsmClient::open(
            robot,
            cstr(endpoint, "endpoint")?,
            cstr(zenoh_config_or_null, "zenoh_config")?,
            cstr(mode, "mode")?,
            cstr(checksum, "checksum")?,
            timeout_s,
        )
    })();
    match opened {
        Ok(c) => {
            *out = Box::into_raw(c);
            CSM_OK
        }
        Err(Error(code, msg)) => {
            if !out.is_null() {
                *out = std::ptr::null_mut();
            }
            write_err(err, err_len, &msg);
            code
        }
    }
}

/// # Safety
/// As [`csm_client_connect`].
#[no_mangle]
pub unsafe extern "C" fn csm_client_open_ex(
    robot: *const c_char,
    endpoint: *const c_char,
    zenoh_config_or_null: *const c_char,
    mode: *const c_char,
    checksum: *const c_char,
    timeout_s: f64,
    err: *mut c_char,
    err_len: usize,
) -> *mut CsmClient {
    let mut c = std::ptr::null_mut();
    csm_client_connect(
        robot,
        endpoint,
        zenoh_config_or_null,
        mode,
        checksum,
        timeout_s,
        &mut c,
        err,
        err_len,
    );
    c
}

/// # Safety
/// As [`csm_client_connect`].
#[no_mangle]
pub unsafe extern "C" fn csm_client_open(
    robot: *const c_char,
    endpoint: *const c_char,
    zenoh_config_or_null: *const c_char,
    timeout_s: f64,
    err: *mut c_char,
    err_len: usize,
) -> *mut CsmClient {
    csm_client_open_ex(
        robot,
        endpoint,
        zenoh_config_or_null,
        std::ptr::null(),
        std::ptr::null(),
        timeout_s,
        err,
        err_len,
    )
}

/// # Safety
/// c is NULL or from csm_client_open, and not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn csm_client_close(c: *mut CsmClient) {
    if !c.is_null() {
        let c = Box::from_raw(c);
        let CsmClient {
            session,
            queriers,
            all,
            watch,
            ..
        } = *c;
        if let Some(w) = watch {
            let _ = w.undeclare().wait();
        }
        for q in queriers.into_iter().chain(all) {
            let _ = q.undeclare().wait();
        }
        let _ = session.close().wait();
    }
}

/// # Safety
/// c is NULL or an open client.
#[no_mangle]
pub unsafe extern "C" fn csm_client_dof(c: *const CsmClient) -> c_int {
    c.as_ref().map_or(0, |c| c.dof as c_int)
}

/// # Safety
/// c is NULL or an open client; the string lives as long as it.
#[no_mangle]
pub unsafe extern "C" fn csm_client_checksum(c: *const CsmClient) -> *const c_char {
    c.as_ref()
        .map_or(std::ptr::null(), |c| c.checksum.as_ptr() as *const c_char)
}

#[allow(clippy::too_many_arguments)]
unsafe fn run(
    c: *mut CsmClient,
    kind: usize,
    batch: usize,
    inputs: &[*const f64],
    outs: &mut [*mut f64],
    rigid: bool,
    err: *mut c_char,
    err_len: usize,
) -> c_int {
    let r = match c.as_mut() {
        None => Err(Error(CSM_EINVAL, "client is NULL".into())),
        Some(_) if kind != 1 && outs.iter().any(|p| p.is_null()) => {
            Err(Error(CSM_EINVAL, "the output is NULL".into()))
        }
        Some(c) => c.call(kind, batch, inputs, outs, rigid),
    };
    finish(r, err, err_len)
}

macro_rules! entry {
    ($name:ident, $kind:expr, $rigid:expr, [$($in:ident),*], [$($out:ident),*]) => {
        /// # Safety
        /// c is an open client; arrays hold batch states; err holds err_len bytes or is NULL.
        #[no_mangle]
        pub unsafe extern "C" fn $name(
            c: *mut CsmClient, batch: usize, $($in: *const f64,)* $($out: *mut f64,)* err: *mut c_char, err_len: usize,
        ) -> c_int {
            run(c, $kind, batch, &[$($in),*], &mut [$($out),*], $rigid, err, err_len)
        }
    };
}

/// # Safety
/// c is an open client; t an open csm_table (or NULL with deadline_s 0); checksum NUL-terminated or NULL; err
/// holds err_len bytes or is NULL.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn csm_client_set_local(
    c: *mut CsmClient,
    deadline_s: f64,
    t: *const c_void,
    checksum: *const c_char,
    dof: c_int,
    torque: Option<TorqueFn>,
    rigid_torque: Option<TorqueFn>,
    err: *mut c_char,
    err_len: usize,
) -> c_int {
    let r = match c.as_mut() {
        None => Err(Error(CSM_EINVAL, "client is NULL".into())),
        Some(c) => cstr(checksum, "checksum")
            .and_then(|s| c.set_local(deadline_s, t, s, dof, torque, rigid_torque)),
    };
    finish(r, err, err_len)
}

/// # Safety
/// c is an open client or NULL; counts holds 4 values or is NULL.
#[no_mangle]
pub unsafe extern "C" fn csm_client_answers(c: *const CsmClient, counts: *mut u64) -> c_int {
    match (c.as_ref(), counts.is_null()) {
        (Some(c), false) => {
            std::slice::from_raw_parts_mut(counts, 4).copy_from_slice(&c.answers);
            CSM_OK
        }
        _ => CSM_EINVAL,
    }
}

/// # Safety
/// c is an open client or NULL.
#[no_mangle]
pub unsafe extern "C" fn csm_client_last_local(c: *const CsmClient) -> c_int {
    c.as_ref().map_or(-1, |c| c.last_local)
}

entry!(csm_client_torque, 0, false, [q, qd, qdd], [tau]);
entry!(csm_client_rigid_torque, 0, true, [q, qd, qdd], [tau]);
entry!(csm_client_terms, 1, false, [q], [g, j, cc]);
entry!(csm_client_inertia, 2, false, [q], [j]);
entry!(csm_client_gravity, 3, false, [q], [g]);
entry!(csm_client_coriolis, 4, false, [q, qd], [h]);
entry!(csm_client_friction, 5, false, [qd], [f]);
entry!(csm_client_accel, 6, false, [q, qd, tau], [qdd]);
entry!(csm_client_rigid_accel, 6, true, [q, qd, tau], [qdd]);

#[cfg(test)]
mod tests {
    use super::*;

    /// decode a reply as `call` does, with a known table "sha256:c…" (no session needed)
    fn decode(raw: &[u8], out: &mut [f64]) -> Result<String> {
        let (checksum, pos) = reply_checksum(raw)?;
        let mut parts = [Part {
            name: "tau",
            per_state: 2,
            len: out.len(),
            out: Some(out),
        }];
        let starts = layout(raw, pos, &parts)?;
        check_finite(raw, &starts, &parts, "torque", "evil")?;
        write_values(raw, &starts, &mut parts);
        Ok(checksum.to_owned())
    }

    #[test]
    fn floats_are_zenoh_ext_layout() {
        // the README's example: a 2-joint torque query, q = (1, 2), qd = 0, qdd = (0.5, 0), as
        // zenoh.ext.z_serialize writes it (LEB128 count, then little-endian doubles)
        let mut ours = Vec::new();
        put_floats(&mut ours, [1.0, 2.0, 0.0, 0.0, 0.5, 0.0].into_iter());
        let mut want = vec![0x06];
        for v in [1.0f64, 2.0, 0.0, 0.0, 0.5, 0.0] {
            want.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(ours, want);
        assert_eq!(&ours[1..9], &[0, 0, 0, 0, 0, 0, 0xf0, 0x3f]);
        let mut long = Vec::new();
        put_floats(&mut long, std::iter::repeat(0.0).take(300));
        assert_eq!(&long[..2], &[0xac, 0x02]); // 300 as LEB128
        assert_eq!(long.len(), 2 + 8 * 300);
    }

    #[test]
    fn crafted_replies_are_refused_before_anything_is_reserved() {
        let mut out = [0.0; 2];
        for raw in [
            &[0x00, 0x80, 0x80, 0x80, 0x40][..], // a 1 GB count with no data
            &[0x03, b'a', b'b'][..],             // a checksum cut short
            &[0x00, 0x03, 0, 0, 0, 0, 0, 0, 0, 0][..],
            &[
                0x00, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01,
            ][..],
            &[0x02, 0xff, 0xfe, 0x00][..], // a checksum that is not UTF-8
            &[][..],
        ] {
            assert!(decode(raw, &mut out).is_err());
        }
        let mut good = vec![0x01, b'c', 0x02];
        good.extend_from_slice(&1.5f64.to_le_bytes());
        good.extend_from_slice(&(-2.0f64).to_le_bytes());
        assert_eq!(decode(&good, &mut out).ok().as_deref(), Some("c"));
        assert_eq!(out, [1.5, -2.0]);
        good.push(0);
        assert!(decode(&good, &mut out).is_err());
    }

    #[test]
    fn non_finite_values_are_refused_by_position_and_nothing_is_written() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut raw = vec![0x01, b'c', 0x04];
            for v in [1.0, 2.0, 3.0, bad] {
                raw.extend_from_slice(&v.to_le_bytes());
            }
            let mut out = [7.0; 4];
            let Err(Error(code, msg)) = decode(&raw, &mut out) else {
                panic!("{bad} accepted")
            };
            assert_eq!(code, CSM_ESERVER);
            assert!(msg.contains("non-finite value: tau[1][1] is"), "{msg}");
            assert_eq!(out, [7.0; 4]);
        }
    }

    #[test]
    fn tokens_are_parsed_strictly() {
        let digest = "ab".repeat(32);
        let good = format!("csm/live/puma560/6/{digest}/1f2e3d/host-12");
        let t = parse_token(&good, "puma560").expect("a server's token");
        assert_eq!(
            (t.dof, t.server.as_str(), t.host.as_str()),
            (6, "1f2e3d", "host-12")
        );
        assert_eq!(t.checksum, format!("sha256:{digest}"));
        assert!(is_checksum(&t.checksum));
        for bad in [
            format!("csm/live/puma560/²/{digest}/1f2e3d/host-12"), // a digit, to Python's isdigit()
            format!(
                "csm/live/puma560/{}/{digest}/1f2e3d/host-12",
                "9".repeat(5000)
            ),
            format!("csm/live/puma560/0/{digest}/1f2e3d/host-12"),
            format!("csm/live/puma560/2000/{digest}/1f2e3d/host-12"),
            format!("csm/live/puma560/6/{}/1f2e3d/host-12", "AB".repeat(32)),
            format!("csm/live/puma560/6/{}/1f2e3d/host-12", "ab".repeat(31)),
            format!("csm/live/puma560/6/{digest}//host-12"),
            format!("csm/live/puma560/6/{digest}/not-hex/host-12"),
            format!("csm/live/puma560/6/{digest}/{}/host-12", "a".repeat(33)),
            format!("csm/live/puma560/6/{digest}/1f2e3d/h\u{202e}st-12"),
            format!("csm/live/puma560/6/{digest}/1f2e3d/h\nst"),
            format!("csm/live/puma560/6/{digest}/1f2e3d/"),
            format!("csm/live/puma560/6/{digest}/1f2e3d/host-12/more"),
            format!("csm/live/puma560/6/{digest}/1f2e3d"),
            format!("csm/live/ur5/6/{digest}/1f2e3d/host-12"),
            format!("csm/dead/puma560/6/{digest}/1f2e3d/host-12"),
        ] {
            assert!(parse_token(&bad, "puma560").is_none(), "{bad:.200}");
        }
    }

    #[test]
    fn the_watch_counts_tables_and_stops_at_its_bound() {
        let mut w = Watch::default();
        let key = |i: usize, d: &str| format!("csm/live/r/6/{}/{i:x}/h-{i}", d.repeat(64));
        for (i, d) in [(1, "a"), (2, "a"), (3, "b")] {
            w.put(&key(i, d), parse_token(&key(i, d), "r").unwrap());
        }
        w.put(&key(1, "a"), parse_token(&key(1, "a"), "r").unwrap()); // declared again: no change
        assert_eq!(w.tables.values().copied().collect::<Vec<_>>(), [2, 1]);
        assert!(
            w.listing().contains("(server 1 on h-1, 2 on h-2)"),
            "{}",
            w.listing()
        );
        w.delete(&key(3, "b"));
        w.delete(&key(3, "b"));
        assert_eq!(w.tables.len(), 1);
        w.delete(&key(1, "a"));
        w.delete(&key(2, "a"));
        assert!(w.tokens.is_empty() && w.tables.is_empty() && w.lost.is_some() && w.seen);
        for i in 0..MAX_TOKENS + 5 {
            w.put(&key(i, "c"), parse_token(&key(i, "c"), "r").unwrap());
        }
        assert_eq!((w.tokens.len(), w.ignored), (MAX_TOKENS, 5));
    }

    #[test]
    fn a_token_gone_during_the_start_is_not_brought_back_by_its_older_answer() {
        let shared = Shared {
            robot: "r".into(),
            watch: Mutex::new(Watch::default()),
            changed: Condvar::new(),
        };
        let key = format!("csm/live/r/6/{}/1/h-1", "a".repeat(64));
        shared.update(&key, SampleKind::Put, false);
        shared.lock().gone_while_seeding = Some(Default::default());
        shared.update(&key, SampleKind::Delete, false);
        shared.update(&key, SampleKind::Put, true); // the liveliness query's answer, from before the delete
        assert!(shared.lock().tokens.is_empty());
        shared.update(&key, SampleKind::Put, false); // declared again: an event, taken
        shared.lock().gone_while_seeding = None;
        assert_eq!(shared.lock().tokens.len(), 1);
    }

    #[test]
    fn messages_from_the_network_are_escaped() {
        assert_eq!(
            printable("csm a\u{202e}b\n\u{1b}[2J", 100),
            "csm a\\u{202e}b\\u{000a}\\u{001b}[2J"
        );
        assert_eq!(
            printable(&"x".repeat(50), 10),
            format!("{}...", "x".repeat(10))
        );
    }
}
