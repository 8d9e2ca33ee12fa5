//! Continuing a session on a new connection: the sealed state snapshot and the table of
//! sessions whose connection dropped.
//!
//! Two ways back, both in PROTOCOL.md byte by byte:
//!
//! - **A resume token** (`SessionStarted.resume_token`): when a session's connection fails
//!   (not when it ends), the server keeps the session, unchanged, for
//!   `--resume-window-secs` under that token, with its last second of frames. A new
//!   stream whose config carries the token takes it back on the same replica.
//! - **A state snapshot**, sent before `ended` when a drain ends the session and
//!   `--resume-key` is set: the session's whole state (settings, GRU state, column ring,
//!   the audio waiting, the clock) in a versioned, size-checked envelope that an
//!   HMAC-SHA256 under the key seals. Any replica with the same key and model takes it.
//!
//! This module knows bytes and time, not sessions: `session/snapshot.rs` writes and reads the
//! body with [`Writer`] and [`Reader`].

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ring::hmac;
use ring::rand::{SecureRandom, SystemRandom};

/// The envelope's first four bytes.
pub const MAGIC: [u8; 4] = *b"FSRS";
/// The body layout written here; a snapshot of any other is refused.
pub const VERSION: u16 = 2;
/// Largest snapshot accepted or made: the largest state a valid config can hold. Decoded
/// input waits at its own rate (mono f32) until a frame takes it, so a session at the
/// lowest frame rate (1 fps) and the highest input rate holds up to a frame period plus
/// the longest look-ahead of it, and a resampler chunk; the rest of a state (column ring,
/// STFT, resampler overlap, smoothing, the recent frames) stays under 128 KiB. The bound
/// still keeps a forged length from costing memory before the MAC is checked.
pub const MAX_SNAPSHOT_BYTES: usize = WAITING_INPUT_BYTES + 128 * 1024;
/// The lowest frame rate a config may ask for (`session::FPS_RANGE`'s start).
pub const MIN_FPS: u32 = 1;
const WAITING_INPUT_BYTES: usize = {
    let rate = crate::dsp::resample::MAX_RATE as usize;
    let look_ahead = crate::dsp::MAX_LOOK_AHEAD_SAMPLES as usize * rate / 44_100;
    (rate / MIN_FPS as usize + look_ahead + 2048) * 4
};
/// Magic, version, reserved, body length.
const HEADER_BYTES: usize = 12;
/// HMAC-SHA256.
const MAC_BYTES: usize = 32;
/// Shortest `--resume-key` taken: below 128 bits a MAC key can be searched for.
pub const MIN_KEY_BYTES: usize = 16;

/// Why a snapshot was refused; every one is the client's INVALID_ARGUMENT.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SnapshotError {
    #[error("resume_snapshot is {0} bytes, more than the {MAX_SNAPSHOT_BYTES} a snapshot can be")]
    Oversized(usize),
    #[error("resume_snapshot is not a facestream snapshot (bad magic or length)")]
    Malformed,
    #[error("resume_snapshot is version {0}; this server reads version {VERSION}")]
    Version(u16),
    #[error("resume_snapshot's seal does not verify: it was changed, or made under another --resume-key")]
    Forged,
    #[error("resume_snapshot is {age_secs:.0} s old, past the {window_secs:.0} s resume window")]
    Stale { age_secs: f64, window_secs: f64 },
    #[error("resume_snapshot's body is cut short or has bytes past its end")]
    Truncated,
    #[error("resume_snapshot: {0}")]
    Mismatch(String),
}

/// The replicas' shared secret (`--resume-key`).
pub struct ResumeKey(hmac::Key);

impl std::fmt::Debug for ResumeKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ResumeKey(..)")
    }
}

impl ResumeKey {
    pub fn new(secret: &[u8]) -> Result<Self, String> {
        if secret.len() < MIN_KEY_BYTES {
            return Err(format!(
                "--resume-key is {} bytes; it must be at least {MIN_KEY_BYTES} (a random string shared by the replicas)",
                secret.len()
            ));
        }
        Ok(Self(hmac::Key::new(hmac::HMAC_SHA256, secret)))
    }

    /// `body` in its envelope: header, body, MAC of both.
    pub fn seal(&self, body: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_BYTES + body.len() + MAC_BYTES);
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend_from_slice(body);
        let tag = hmac::sign(&self.0, &out);
        out.extend_from_slice(tag.as_ref());
        out
    }

    /// The body of a sealed snapshot, once its size, header and MAC check out.
    pub fn open<'a>(&self, sealed: &'a [u8]) -> Result<&'a [u8], SnapshotError> {
        if sealed.len() > MAX_SNAPSHOT_BYTES {
            return Err(SnapshotError::Oversized(sealed.len()));
        }
        if sealed.len() < HEADER_BYTES + MAC_BYTES || sealed[..4] != MAGIC {
            return Err(SnapshotError::Malformed);
        }
        let version = u16::from_le_bytes([sealed[4], sealed[5]]);
        let len = u32::from_le_bytes(sealed[8..12].try_into().expect("4 bytes")) as usize;
        if HEADER_BYTES + len + MAC_BYTES != sealed.len() {
            return Err(SnapshotError::Malformed);
        }
        let (signed, tag) = sealed.split_at(HEADER_BYTES + len);
        hmac::verify(&self.0, signed, tag).map_err(|_| SnapshotError::Forged)?;
        // Checked after the MAC: an unsealed version number says nothing.
        if version != VERSION {
            return Err(SnapshotError::Version(version));
        }
        Ok(&signed[HEADER_BYTES..])
    }
}

/// Milliseconds since the Unix epoch: snapshots carry wall-clock time, since they travel
/// between machines.
pub fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// Refuses a snapshot made more than `window` ago (or, past clock skew, in the future).
pub fn check_age(issued_ms: u64, window: Duration) -> Result<(), SnapshotError> {
    let now = unix_ms();
    let age_ms = now.abs_diff(issued_ms);
    if age_ms > window.as_millis() as u64 {
        return Err(SnapshotError::Stale {
            age_secs: age_ms as f64 / 1000.0,
            window_secs: window.as_secs_f64(),
        });
    }
    Ok(())
}

/// A new resume token of the replica named `replica` (`--replica-id`): `NAME.` and 128
/// random bits as 32 hex digits, or the hex digits alone without a name.
pub fn new_token_of(replica: Option<&str>) -> String {
    match replica {
        Some(name) => format!("{name}.{}", new_token()),
        None => new_token(),
    }
}

/// A new resume token: 128 random bits, as 32 hex digits.
pub fn new_token() -> String {
    let mut bytes = [0u8; 16];
    SystemRandom::new()
        .fill(&mut bytes)
        .expect("the system's random source works");
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Little-endian writer of a snapshot body.
#[derive(Default)]
pub struct Writer(pub Vec<u8>);

impl Writer {
    pub fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    pub fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i64(&mut self, v: i64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    /// u16 byte length, then UTF-8.
    pub fn str(&mut self, v: &str) {
        let v = &v.as_bytes()[..v.len().min(u16::MAX as usize)];
        self.u16(v.len() as u16);
        self.0.extend_from_slice(v);
    }
    pub fn bytes32(&mut self, v: &[u8; 32]) {
        self.0.extend_from_slice(v);
    }
    /// u32 count, then the floats.
    pub fn f32s(&mut self, v: &[f32]) {
        self.u32(v.len() as u32);
        for x in v {
            self.f32(*x);
        }
    }
}

/// Reader of a snapshot body; every read checks what is left.
pub struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    pub fn new(body: &'a [u8]) -> Self {
        Self(body)
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], SnapshotError> {
        if self.0.len() < n {
            return Err(SnapshotError::Truncated);
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Ok(head)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], SnapshotError> {
        Ok(self.take(N)?.try_into().expect("N bytes"))
    }
    pub fn u8(&mut self) -> Result<u8, SnapshotError> {
        Ok(self.take(1)?[0])
    }
    pub fn u16(&mut self) -> Result<u16, SnapshotError> {
        self.array().map(u16::from_le_bytes)
    }
    pub fn u32(&mut self) -> Result<u32, SnapshotError> {
        self.array().map(u32::from_le_bytes)
    }
    pub fn u64(&mut self) -> Result<u64, SnapshotError> {
        self.array().map(u64::from_le_bytes)
    }
    pub fn i64(&mut self) -> Result<i64, SnapshotError> {
        self.array().map(i64::from_le_bytes)
    }
    pub fn f32(&mut self) -> Result<f32, SnapshotError> {
        self.array().map(f32::from_le_bytes)
    }
    pub fn f64(&mut self) -> Result<f64, SnapshotError> {
        self.array().map(f64::from_le_bytes)
    }
    pub fn str(&mut self) -> Result<String, SnapshotError> {
        let n = self.u16()? as usize;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| SnapshotError::Truncated)
    }
    pub fn bytes32(&mut self) -> Result<[u8; 32], SnapshotError> {
        self.array()
    }
    pub fn f32s(&mut self) -> Result<Vec<f32>, SnapshotError> {
        let n = self.u32()? as usize;
        let raw = self.take(n.checked_mul(4).ok_or(SnapshotError::Truncated)?)?;
        Ok(raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }
    /// Fails unless the whole body was read.
    pub fn finish(self) -> Result<(), SnapshotError> {
        if self.0.is_empty() {
            Ok(())
        } else {
            Err(SnapshotError::Truncated)
        }
    }
}

/// Sessions whose connection dropped, by resume token, each until its window ends, with
/// the tenant each belongs to: a tenant's parked sessions are bounded by its own share, and
/// making room only ever drops the parking tenant's own oldest, never another's.
pub struct Parked<T> {
    entries: Mutex<HashMap<String, ParkedEntry<T>>>,
    /// How long a dropped session waits for its client.
    window: Duration,
    /// Most sessions kept in all: dropped connections cannot hold more memory than live
    /// sessions could.
    capacity: usize,
}

struct ParkedEntry<T> {
    until: Instant,
    tenant: String,
    value: T,
}

/// What [`Parked::park`] did with a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parking {
    Parked,
    /// Parked, after dropping the tenant's own oldest to stay within its share.
    ParkedDroppingOwnOldest,
    /// Not parked: the table is full of other tenants' sessions (or parking is off).
    Refused,
}

impl<T> Parked<T> {
    pub fn new(window: Duration, capacity: usize) -> Self {
        Self {
            entries: Mutex::new(HashMap::new()),
            window,
            capacity,
        }
    }

    pub fn window(&self) -> Duration {
        self.window
    }

    /// Keeps `value` of `tenant` under `token` for the window. `share` bounds what the
    /// tenant may hold parked (its cap of live sessions, where it has one): past it, or
    /// when the table is full, the tenant's own oldest goes. A full table with none of the
    /// tenant's own is not emptied for it.
    pub fn park(&self, token: String, tenant: &str, share: usize, value: T) -> Parking {
        if self.window.is_zero() || self.capacity == 0 || share == 0 {
            return Parking::Refused;
        }
        let mut entries = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        entries.retain(|_, e| e.until > now);
        let mut dropped = false;
        loop {
            let own = entries.values().filter(|e| e.tenant == tenant).count();
            if own < share.min(self.capacity) && entries.len() < self.capacity {
                break;
            }
            let oldest = entries
                .iter()
                .filter(|(_, e)| e.tenant == tenant)
                .min_by_key(|(_, e)| e.until)
                .map(|(k, _)| k.clone());
            match oldest {
                Some(k) => {
                    entries.remove(&k);
                    dropped = true;
                }
                None => return Parking::Refused,
            }
        }
        entries.insert(
            token,
            ParkedEntry {
                until: now + self.window,
                tenant: tenant.to_owned(),
                value,
            },
        );
        if dropped {
            Parking::ParkedDroppingOwnOldest
        } else {
            Parking::Parked
        }
    }

    /// Takes back what `token` holds, if its window has not ended and `check` accepts it;
    /// a refused check leaves it parked as it was. `Ok(None)`: nothing is parked there.
    pub fn take_if<E>(
        &self,
        token: &str,
        check: impl FnOnce(&str, &T) -> Result<(), E>,
    ) -> Result<Option<T>, E> {
        let mut entries = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        entries.retain(|_, e| e.until > now);
        let Some(entry) = entries.get(token) else {
            return Ok(None);
        };
        check(&entry.tenant, &entry.value)?;
        Ok(entries.remove(token).map(|e| e.value))
    }

    /// Drops what has expired; returns how many are kept.
    pub fn purge(&self) -> usize {
        let mut entries = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        entries.retain(|_, e| e.until > now);
        entries.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(s: &str) -> ResumeKey {
        ResumeKey::new(s.as_bytes()).unwrap()
    }

    #[test]
    fn a_sealed_body_opens_under_its_key_only() {
        let k = key("0123456789abcdef-replicas");
        let sealed = k.seal(b"state");
        assert_eq!(k.open(&sealed).unwrap(), b"state");
        assert_eq!(
            key("another key of sixteen").open(&sealed),
            Err(SnapshotError::Forged)
        );
    }

    #[test]
    fn any_changed_byte_is_refused() {
        let k = key("0123456789abcdef");
        let sealed = k.seal(&[7u8; 100]);
        for i in 0..sealed.len() {
            let mut bad = sealed.clone();
            bad[i] ^= 1;
            assert!(k.open(&bad).is_err(), "byte {i} changed and still opened");
        }
    }

    #[test]
    fn size_header_and_version_are_checked() {
        let k = key("0123456789abcdef");
        assert_eq!(
            k.open(&vec![0; MAX_SNAPSHOT_BYTES + 1]),
            Err(SnapshotError::Oversized(MAX_SNAPSHOT_BYTES + 1))
        );
        assert_eq!(k.open(b"FSRS"), Err(SnapshotError::Malformed));
        let mut sealed = k.seal(b"x");
        sealed.push(0);
        assert_eq!(k.open(&sealed), Err(SnapshotError::Malformed));
        // A sealed envelope of another version: the MAC holds, the version does not.
        let mut other = Vec::new();
        other.extend_from_slice(&MAGIC);
        other.extend_from_slice(&(VERSION + 1).to_le_bytes());
        other.extend_from_slice(&0u16.to_le_bytes());
        other.extend_from_slice(&1u32.to_le_bytes());
        other.push(b'x');
        let tag = hmac::sign(&k.0, &other);
        other.extend_from_slice(tag.as_ref());
        assert_eq!(k.open(&other), Err(SnapshotError::Version(VERSION + 1)));
    }

    #[test]
    fn short_keys_are_refused() {
        assert!(ResumeKey::new(b"short").is_err());
    }

    #[test]
    fn old_snapshots_are_stale() {
        let w = Duration::from_secs(30);
        assert!(check_age(unix_ms(), w).is_ok());
        assert!(matches!(
            check_age(unix_ms() - 31_000, w),
            Err(SnapshotError::Stale { .. })
        ));
    }

    #[test]
    fn bodies_read_back_and_short_ones_fail() {
        let mut w = Writer::default();
        w.u8(1);
        w.u16(2);
        w.u32(3);
        w.u64(4);
        w.i64(-5);
        w.f32(0.5);
        w.f64(0.25);
        w.str("model");
        w.f32s(&[1.0, 2.0]);
        let mut r = Reader::new(&w.0);
        assert_eq!(r.u8().unwrap(), 1);
        assert_eq!(r.u16().unwrap(), 2);
        assert_eq!(r.u32().unwrap(), 3);
        assert_eq!(r.u64().unwrap(), 4);
        assert_eq!(r.i64().unwrap(), -5);
        assert_eq!(r.f32().unwrap(), 0.5);
        assert_eq!(r.f64().unwrap(), 0.25);
        assert_eq!(r.str().unwrap(), "model");
        assert_eq!(r.f32s().unwrap(), vec![1.0, 2.0]);
        r.finish().unwrap();
        assert_eq!(Reader::new(&w.0[..3]).u32(), Err(SnapshotError::Truncated));
        assert_eq!(Reader::new(&[1, 2]).finish(), Err(SnapshotError::Truncated));
        // A count of 9 floats with none behind it.
        assert_eq!(
            Reader::new(&[9, 0, 0, 0]).f32s(),
            Err(SnapshotError::Truncated)
        );
    }

    fn take(p: &Parked<i32>, token: &str) -> Option<i32> {
        p.take_if(token, |_, _| Ok::<(), ()>(())).unwrap()
    }

    #[test]
    fn parked_sessions_expire_and_are_taken_once() {
        let p = Parked::new(Duration::from_millis(50), 2);
        assert_eq!(p.park("a".into(), "t", 9, 1), Parking::Parked);
        assert_eq!(take(&p, "a"), Some(1));
        assert_eq!(take(&p, "a"), None);
        p.park("b".into(), "t", 9, 2);
        p.park("c".into(), "t", 9, 3);
        assert_eq!(
            p.park("d".into(), "t", 9, 4),
            Parking::ParkedDroppingOwnOldest
        );
        assert_eq!(p.purge(), 2, "the oldest gave way");
        assert_eq!(take(&p, "b"), None);
        // The window ends (the event waited for is the clock passing it).
        let until = Instant::now() + Duration::from_millis(60);
        while Instant::now() < until {
            std::hint::spin_loop();
        }
        assert_eq!(take(&p, "c"), None);
        let off = Parked::new(Duration::ZERO, 2);
        assert_eq!(off.park("e".into(), "t", 9, 5), Parking::Refused);
        assert_eq!(take(&off, "e"), None);
    }

    #[test]
    fn a_refused_take_leaves_the_session_parked() {
        let p = Parked::new(Duration::from_secs(30), 4);
        p.park("a".into(), "acme", 9, 7);
        assert_eq!(p.take_if("a", |_, _| Err("no")), Err("no"));
        assert_eq!(
            p.take_if("a", |t, v| if t == "acme" && *v == 7 {
                Ok(())
            } else {
                Err("no")
            }),
            Ok(Some(7))
        );
        assert_eq!(p.take_if("a", |_, _| Ok::<(), ()>(())), Ok(None));
    }

    #[test]
    fn a_tenant_makes_room_from_its_own_sessions_only() {
        let p = Parked::new(Duration::from_secs(30), 4);
        p.park("victim".into(), "quiet", 9, 0);
        // A churning tenant capped at 3 keeps at most 3 parked, dropping its own oldest.
        for k in 1..=45 {
            p.park(format!("churn{k}"), "noisy", 3, k);
        }
        assert_eq!(p.purge(), 4);
        assert_eq!(
            take(&p, "victim"),
            Some(0),
            "another tenant's session stays"
        );
        assert_eq!(take(&p, "churn42"), None);
        assert_eq!(take(&p, "churn45"), Some(45));
        // A full table of others' sessions is not emptied for a newcomer without a share in it.
        let q = Parked::new(Duration::from_secs(30), 2);
        q.park("x".into(), "a", 9, 1);
        q.park("y".into(), "b", 9, 2);
        assert_eq!(q.park("z".into(), "c", 9, 3), Parking::Refused);
        assert_eq!(
            (take(&q, "x"), take(&q, "y"), take(&q, "z")),
            (Some(1), Some(2), None)
        );
    }

    #[test]
    fn a_named_replicas_tokens_begin_with_its_name() {
        let t = new_token_of(Some("facestream-2"));
        let (name, hex) = t.split_once('.').unwrap();
        assert_eq!(name, "facestream-2");
        assert!(hex.len() == 32 && hex.bytes().all(|b| b.is_ascii_hexdigit()));
        assert!(!new_token_of(None).contains('.'));
    }

    #[test]
    fn tokens_are_random_hex() {
        let (a, b) = (new_token(), new_token());
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
    }
}
