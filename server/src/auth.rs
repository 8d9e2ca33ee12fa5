//! API keys: who may open a session, under which tenant name, and how many at once.
//!
//! The key file (`--api-keys-file`) holds one entry per line; a line whose first
//! non-blank character is `#` is a comment (a `#` anywhere else is part of the entry, so
//! it cannot cut a key):
//!
//! ```text
//! KEY                      a key; its tenant is named after the key itself: "key-" and
//!                          the first 12 hex digits of its SHA-256, so removing,
//!                          reordering or renaming other lines moves nothing
//! NAME:KEY                 a key and the tenant name logs and metrics use
//! NAME:KEY:MAX_SESSIONS    the same, with a cap on that tenant's open sessions
//! NAME:sha256:HEX          the key's SHA-256 (64 hex digits) instead of the key
//! NAME:sha256:HEX:MAX      …and a cap
//! ```
//!
//! Keys are never kept: each is held as its SHA-256, and a presented key is hashed and
//! compared with every entry in constant time, so neither timing nor a memory dump gives
//! a key away. A tenant name may repeat (several keys, one tenant); its cap is the
//! smallest given.

use std::collections::HashMap;

use subtle::ConstantTimeEq;

/// Longest key accepted from a client: hashing is cheap, but a megabyte of "key" is not
/// a key.
pub const MAX_KEY_BYTES: usize = 512;
/// Longest tenant name, as it goes into logs and metric labels.
pub const MAX_NAME_BYTES: usize = 64;

#[derive(Debug, Clone)]
struct Entry {
    tenant: String,
    digest: [u8; 32],
}

/// The checked contents of a key file.
#[derive(Debug, Clone, Default)]
pub struct KeyRing {
    entries: Vec<Entry>,
    /// Tenant → most sessions open at once.
    caps: HashMap<String, usize>,
}

fn sha256(data: &[u8]) -> [u8; 32] {
    let d = ring::digest::digest(&ring::digest::SHA256, data);
    d.as_ref().try_into().expect("SHA-256 is 32 bytes")
}

fn hex32(s: &str) -> Option<[u8; 32]> {
    if s.len() != 64 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

/// The tenant name of a key given without one: derived from the key (a prefix of its
/// SHA-256), never from where it sits in the file, so a tenant's sessions, caps and
/// metrics stay its own when other lines change.
fn unnamed_tenant(digest: &[u8; 32]) -> String {
    let hex: String = digest[..6].iter().map(|b| format!("{b:02x}")).collect();
    format!("key-{hex}")
}

impl KeyRing {
    /// Parses a key file; `origin` names it in errors, which give the line (never the key).
    pub fn parse(text: &str, origin: &str) -> Result<Self, String> {
        let mut ring = KeyRing::default();
        for (n, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let at = |msg: &str| format!("{origin}:{}: {msg}", n + 1);
            let fields: Vec<&str> = line.split(':').collect();
            let (tenant, digest, cap) = match fields.as_slice() {
                [key] => {
                    let digest = sha256(key.as_bytes());
                    (unnamed_tenant(&digest), digest, None)
                }
                [name, "sha256", hex] => (
                    name.to_string(),
                    hex32(hex).ok_or_else(|| at("sha256: needs 64 hex digits"))?,
                    None,
                ),
                [name, "sha256", hex, cap] => (
                    name.to_string(),
                    hex32(hex).ok_or_else(|| at("sha256: needs 64 hex digits"))?,
                    Some(*cap),
                ),
                [name, key] => (name.to_string(), sha256(key.as_bytes()), None),
                [name, key, cap] => (name.to_string(), sha256(key.as_bytes()), Some(*cap)),
                _ => return Err(at("expected KEY, NAME:KEY or NAME:KEY:MAX_SESSIONS")),
            };
            if tenant.is_empty()
                || tenant.len() > MAX_NAME_BYTES
                || !tenant
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b))
            {
                return Err(at(&format!(
                    "the tenant name must be 1 to {MAX_NAME_BYTES} of A-Z a-z 0-9 - _ ."
                )));
            }
            if fields.len() >= 2
                && fields[fields.len() - if cap.is_some() { 2 } else { 1 }].is_empty()
            {
                return Err(at("empty key"));
            }
            if let Some(cap) = cap {
                let cap: usize = cap
                    .trim()
                    .parse()
                    .ok()
                    .filter(|c| *c > 0)
                    .ok_or_else(|| at("MAX_SESSIONS must be a whole number above 0"))?;
                let slot = ring.caps.entry(tenant.clone()).or_insert(cap);
                *slot = (*slot).min(cap);
            }
            ring.entries.push(Entry { tenant, digest });
        }
        if ring.entries.is_empty() {
            return Err(format!(
                "{origin}: holds no key (an empty key file would lock everyone out)"
            ));
        }
        Ok(ring)
    }

    /// The tenant of a presented key, or `None`. Every entry is compared, in constant
    /// time, whatever matches.
    pub fn tenant(&self, key: &str) -> Option<&str> {
        if key.is_empty() || key.len() > MAX_KEY_BYTES {
            return None;
        }
        let d = sha256(key.as_bytes());
        let mut found = None;
        for e in &self.entries {
            if bool::from(e.digest.ct_eq(&d)) && found.is_none() {
                found = Some(e.tenant.as_str());
            }
        }
        found
    }

    /// How many sessions `tenant` may hold at once, when capped.
    pub fn cap(&self, tenant: &str) -> Option<usize> {
        self.caps.get(tenant).copied()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// The key in an `authorization` value: `Bearer KEY` (the scheme in any case).
pub fn bearer(value: &str) -> Option<&str> {
    let (scheme, key) = value.trim().split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| key.trim())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(d: [u8; 32]) -> String {
        d.iter().map(|b| format!("{b:02x}")).collect()
    }

    #[test]
    fn keys_names_digests_and_caps() {
        let text = format!(
            "# ours\nplainkey\nacme:acme-secret:2\nacme:acme-second:5\nbeta:sha256:{}\n\n",
            hex(sha256(b"beta-secret"))
        );
        let ring = KeyRing::parse(&text, "keys.txt").unwrap();
        assert_eq!(ring.len(), 4);
        let plain = unnamed_tenant(&sha256(b"plainkey"));
        assert!(plain.starts_with("key-") && plain.len() == 16, "{plain}");
        assert_eq!(ring.tenant("plainkey"), Some(plain.as_str()));
        // Another line before it, or none, changes nothing: the name comes from the key.
        let moved = KeyRing::parse("other-key\n# a comment\n\nplainkey\n", "k").unwrap();
        assert_eq!(moved.tenant("plainkey"), Some(plain.as_str()));
        assert_ne!(moved.tenant("other-key"), moved.tenant("plainkey"));
        // A '#' inside an entry is part of it; only a line that starts with one is a comment.
        let hashy =
            KeyRing::parse("acme:abc#defghijklmnopqrstuvwxyz0123\n  # note\n", "k").unwrap();
        assert_eq!(hashy.len(), 1);
        assert_eq!(
            hashy.tenant("abc#defghijklmnopqrstuvwxyz0123"),
            Some("acme")
        );
        assert_eq!(hashy.tenant("abc"), None);
        assert_eq!(ring.tenant("acme-secret"), Some("acme"));
        assert_eq!(ring.tenant("acme-second"), Some("acme"));
        assert_eq!(ring.tenant("beta-secret"), Some("beta"));
        assert_eq!(
            ring.tenant(&hex(sha256(b"beta-secret"))),
            None,
            "the digest is not the key"
        );
        assert_eq!(ring.tenant("nope"), None);
        assert_eq!(ring.tenant(""), None);
        assert_eq!(ring.tenant(&"x".repeat(10_000)), None);
        assert_eq!(ring.cap("acme"), Some(2), "the smallest cap of a tenant");
        assert_eq!(ring.cap("beta"), None);
    }

    #[test]
    fn a_bad_key_file_names_the_line_and_never_the_key() {
        for (text, want) in [
            ("", "holds no key"),
            ("# only a comment", "holds no key"),
            ("a:b:c:d:e", "k:1: expected KEY"),
            ("ok\nbad name:key", "k:2: the tenant name"),
            ("n:sha256:abc", "k:1: sha256: needs 64 hex digits"),
            ("n:secret:0", "k:1: MAX_SESSIONS must be"),
            ("n:secret:many", "k:1: MAX_SESSIONS must be"),
            ("n:", "k:1: empty key"),
        ] {
            let e = KeyRing::parse(text, "k").unwrap_err();
            assert!(e.contains(want), "{text:?}: {e}");
            assert!(!e.contains("secret"), "{e}");
        }
    }

    #[test]
    fn bearer_values() {
        assert_eq!(bearer("Bearer abc"), Some("abc"));
        assert_eq!(bearer("bearer  abc "), Some("abc"));
        assert_eq!(bearer("Basic abc"), None);
        assert_eq!(bearer("abc"), None);
    }
}
