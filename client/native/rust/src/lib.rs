//! The csm service's native client: the `csm_client_*` calls of `csm.h`, over Zenoh.
//!
//! Queries and replies are the documented wire format (the README's "Wire format"): a query is a float64
//! sequence (LEB128 count, then little-endian doubles), a reply `(checksum: string, values: float64
//! sequence...)`. Replies are untrusted: every length is checked against the bytes that are there and
//! against what the query asked for before anything is read, and values go straight into the caller's
//! buffers.

use std::ffi::{c_char, c_int, CStr, CString};
use std::time::Duration;

use zenoh::bytes::{Encoding, ZBytes};
use zenoh::query::Querier;
use zenoh::{Config, Session, Wait};

pub const CSM_OK: c_int = 0;
pub const CSM_EINVAL: c_int = 1;
pub const CSM_ETIMEOUT: c_int = 8;
pub const CSM_ESERVER: c_int = 9;
pub const CSM_ECHECKSUM: c_int = 10;
pub const CSM_ECONNECT: c_int = 11;

/// What each kind of query carries per state (fields of n) and what its reply holds per state (powers of n).
const KINDS: [(&str, usize, &[u32]); 7] = [
    ("torque", 3, &[1]),
    ("terms", 1, &[1, 2, 3]),
    ("inertia", 1, &[2]),
    ("gravity", 1, &[1]),
    ("coriolis", 2, &[1]),
    ("friction", 1, &[1]),
    ("accel", 3, &[1]),
];

struct Error(c_int, String);

type Result<T> = std::result::Result<T, Error>;

/// One session to the csm service of one robot.
pub struct CsmClient {
    session: Session,
    robot: String,
    timeout: f64,
    queriers: Vec<Querier<'static>>,
    info: Querier<'static>,
    pinned: Option<String>,
    dof: usize,
    checksum: CString,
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

/// Decode a reply `(checksum, seq_1, ...)` into `outs`, each of exactly its length; returns the checksum.
/// The whole reply is checked before any output is written.
fn decode_reply(
    buf: &[u8],
    outs: &mut [&mut [f64]],
    accept: &dyn Fn(&str) -> Result<()>,
) -> Result<String> {
    let mut pos = 0;
    let len = get_count(buf, &mut pos, 1, "the checksum")?;
    let checksum = std::str::from_utf8(&buf[pos..pos + len])
        .map_err(|_| Error(CSM_ESERVER, "reply checksum is not UTF-8".into()))?
        .to_owned();
    pos += len;
    let mut starts = Vec::with_capacity(outs.len());
    for (k, out) in outs.iter().enumerate() {
        let what = format!("array {k}");
        let n = get_count(buf, &mut pos, 8, &what)?;
        if n != out.len() {
            return Err(Error(
                CSM_ESERVER,
                format!("reply {what} has {n} values, expected {}", out.len()),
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
    accept(&checksum)?;
    for (out, start) in outs.iter_mut().zip(starts) {
        for (i, v) in out.iter_mut().enumerate() {
            let at = start + 8 * i;
            *v = f64::from_le_bytes(buf[at..at + 8].try_into().unwrap());
        }
    }
    Ok(checksum)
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
    move |e| Error(code, format!("{what}: {e}"))
}

impl CsmClient {
    fn open(
        robot: &str,
        endpoint: Option<&str>,
        config: Option<&str>,
        mode: Option<&str>,
        pinned: Option<&str>,
        timeout: f64,
    ) -> Result<Self> {
        if !(timeout > 0.0 && timeout.is_finite()) {
            return Err(Error(
                CSM_EINVAL,
                format!("timeout {timeout} s, expected a positive number"),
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
            let list = serde_json::to_string(&[e]).unwrap();
            conf.insert_json5("connect/endpoints", &list)
                .map_err(zerr(CSM_ECONNECT, &format!("endpoint {e:?}")))?;
        }
        let session = zenoh::open(conf)
            .wait()
            .map_err(zerr(CSM_ECONNECT, "cannot open Zenoh session"))?;
        let t = Duration::from_secs_f64(timeout);
        let declare = |kind: &str| {
            session
                .declare_querier(format!("csm/{robot}/{kind}"))
                .timeout(t)
                .wait()
                .map_err(zerr(CSM_ECONNECT, "cannot declare querier"))
        };
        let mut queriers = Vec::new();
        for (kind, _, _) in KINDS {
            queriers.push(declare(kind)?);
        }
        let info = declare("info")?;
        let mut c = CsmClient {
            session,
            robot: robot.to_owned(),
            timeout,
            queriers,
            info,
            pinned: pinned.map(str::to_owned),
            dof: 0,
            checksum: CString::default(),
        };
        c.await_server(&c.info, "info")?;
        let doc = c.info_json()?;
        let dof = doc["dof"].as_u64().filter(|&d| (1..=1024).contains(&d));
        let checksum = doc["checksum"].as_str();
        let (Some(dof), Some(checksum)) = (dof, checksum) else {
            return Err(Error(
                CSM_ESERVER,
                format!("malformed info reply from csm/{robot}: no dof or checksum"),
            ));
        };
        c.dof = dof as usize;
        c.checksum = CString::new(checksum)
            .map_err(|_| Error(CSM_ESERVER, "checksum holds a NUL".into()))?;
        c.check(checksum)?;
        Ok(c)
    }

    fn check(&self, got: &str) -> Result<()> {
        match &self.pinned {
            Some(p) if p != got => Err(Error(
                CSM_ECHECKSUM,
                format!(
                    "csm/{} answered from table {got}, expected the pinned {p}",
                    self.robot
                ),
            )),
            _ => Ok(()),
        }
    }

    /// One query, one reply's bytes (the first reply; an error reply is the server's message).
    fn ask(
        &self,
        querier: &Querier<'static>,
        kind: &str,
        payload: Option<Vec<u8>>,
        rigid: bool,
    ) -> Result<Vec<u8>> {
        let mut get = querier.get();
        if let Some(p) = payload {
            get = get
                .payload(ZBytes::from(p))
                .encoding(Encoding::ZENOH_SERIALIZED);
        }
        if rigid {
            get = get.parameters("rigid=true");
        }
        let replies = get.wait().map_err(zerr(CSM_ESERVER, "query failed"))?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => Err(Error(
                    CSM_ESERVER,
                    e.payload()
                        .try_to_string()
                        .map(|s| s.into_owned())
                        .unwrap_or_else(|_| "error reply".into()),
                )),
            },
            Err(_) => {
                let why = if querier
                    .matching_status()
                    .wait()
                    .map(|m| m.matching())
                    .unwrap_or(true)
                {
                    "no reply"
                } else {
                    "no csm server reachable"
                };
                Err(Error(
                    CSM_ETIMEOUT,
                    format!(
                        "{why} for csm/{}/{kind} within {} s",
                        self.robot, self.timeout
                    ),
                ))
            }
        }
    }

    /// Wait up to the timeout for a queryable on `kind`'s key: a session's routes take a moment to form.
    fn await_server(&self, querier: &Querier<'static>, kind: &str) -> Result<()> {
        let deadline = std::time::Instant::now() + Duration::from_secs_f64(self.timeout);
        loop {
            let matching = querier
                .matching_status()
                .wait()
                .map(|m| m.matching())
                .unwrap_or(true);
            if matching {
                return Ok(());
            }
            if std::time::Instant::now() >= deadline {
                return Err(Error(
                    CSM_ETIMEOUT,
                    format!(
                        "no csm server for csm/{}/{kind} reachable within {} s",
                        self.robot, self.timeout
                    ),
                ));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn info_json(&self) -> Result<serde_json::Value> {
        let raw = self.ask(&self.info, "info", None, false)?;
        serde_json::from_slice(&raw).map_err(|e| {
            Error(
                CSM_ESERVER,
                format!("malformed info reply from csm/{}: {e}", self.robot),
            )
        })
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
        let (name, fields, powers) = KINDS[kind];
        let n = self.dof;
        if batch == 0 {
            return Ok(());
        }
        if batch > 10_000_000 {
            return Err(Error(
                CSM_EINVAL,
                format!("batch of {batch} states, expected at most 10,000,000"),
            ));
        }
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
        let mut query = Vec::with_capacity(10 + 8 * batch * n * fields);
        // state after state, each its fields in order
        let values = (0..batch).flat_map(|s| {
            ins.iter()
                .flat_map(move |x| x[s * n..(s + 1) * n].iter().copied())
        });
        put_floats(&mut query, ExactIter(values, batch * n * fields));
        let raw = self.ask(&self.queriers[kind], name, Some(query), rigid)?;
        // outputs the caller does not want (NULL), and a terms reply's drives, are decoded into scratch
        let mut lens: Vec<usize> = (0..outs.len()).map(|k| batch * n.pow(powers[k])).collect();
        if name == "terms" {
            lens.push(4 * n);
        }
        let mut own: Vec<Vec<f64>> = lens
            .iter()
            .enumerate()
            .map(|(k, &len)| {
                if k >= outs.len() || outs[k].is_null() {
                    vec![0.0; len]
                } else {
                    Vec::new()
                }
            })
            .collect();
        let mut slices: Vec<&mut [f64]> = Vec::with_capacity(lens.len());
        for (k, buf) in own.iter_mut().enumerate() {
            if buf.is_empty() && lens[k] > 0 {
                slices.push(unsafe { std::slice::from_raw_parts_mut(outs[k], lens[k]) });
            } else {
                slices.push(buf.as_mut_slice());
            }
        }
        decode_reply(&raw, &mut slices, &|got| self.check(got)).map(|_| ())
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
/// Strings are NUL-terminated or NULL; err holds err_len bytes or is NULL.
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
    let opened = (|| {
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
        Ok(c) => Box::into_raw(Box::new(c)),
        Err(Error(_, msg)) => {
            write_err(err, err_len, &msg);
            std::ptr::null_mut()
        }
    }
}

/// # Safety
/// As [`csm_client_open_ex`].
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
            info,
            ..
        } = *c;
        for q in queriers {
            let _ = q.undeclare().wait();
        }
        let _ = info.undeclare().wait();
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
    c.as_ref().map_or(std::ptr::null(), |c| c.checksum.as_ptr())
}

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
        ] {
            assert!(decode_reply(raw, &mut [&mut out[..]], &|_| Ok(())).is_err());
        }
        let mut good = vec![0x01, b'c', 0x02];
        good.extend_from_slice(&1.5f64.to_le_bytes());
        good.extend_from_slice(&(-2.0f64).to_le_bytes());
        assert_eq!(
            decode_reply(&good, &mut [&mut out[..]], &|_| Ok(()))
                .ok()
                .as_deref(),
            Some("c")
        );
        assert_eq!(out, [1.5, -2.0]);
        good.push(0);
        assert!(decode_reply(&good, &mut [&mut out[..]], &|_| Ok(())).is_err());
    }
}
