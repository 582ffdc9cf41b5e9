//! Resume tokens: a session's whole servo state, signed, so that any
//! replica holding the same key continues a session another replica
//! served (a reconnect the balancer sends elsewhere, a rollout, an
//! eviction, a replica killed outright).
//!
//! Why a token and not a shared store: the state is small (under a
//! kilobyte at m = 3), it changes every frame at 40 Hz, and a grasp must
//! not stall on a store's round trip or fail with the store. The client
//! already holds the session's id; it holds the latest token beside it
//! (every ServoCommand carries one) and sends it back in ServoStart. A
//! replica that has the session live uses whichever state is newer.
//!
//! Layout: version byte, then the postcard encoding of [`Payload`], then
//! HMAC-SHA256 over both under the replicas' shared key. The payload binds
//! the session id, the control weights (a token never resumes on other
//! weights) and the time it was issued (a token older than the session
//! TTL is expired, as the session would be). The client can read nothing
//! it could not already see; it can change nothing without the key.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use hmac::{Hmac, Mac};
use sha2::Sha256;

use super::state::ServoState;
use super::SessionOptions;

/// The token format's version. postcard is positional, so a field added
/// anywhere in [`Payload`] (the session's options and state included)
/// changes the layout: the version moves with it, and a token of another
/// version is refused as such instead of being misread.
pub const TOKEN_VERSION: u8 = 3;

/// Shortest key accepted, bytes: HMAC-SHA256 keys shorter than its output
/// weaken it.
pub const MIN_KEY_BYTES: usize = 32;

/// Largest token accepted, bytes (the state is under a kilobyte).
pub const MAX_TOKEN_BYTES: usize = 16 * 1024;

const MAC_BYTES: usize = 32;

/// The key replicas share to sign and check tokens (kept as the keyed
/// HMAC state, cloned per use; never printed).
#[derive(Clone)]
pub struct ResumeKey(Hmac<Sha256>);

impl std::fmt::Debug for ResumeKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ResumeKey(..)")
    }
}

impl ResumeKey {
    /// A key of at least [`MIN_KEY_BYTES`].
    pub fn new(bytes: &[u8]) -> Result<Self, ResumeError> {
        if bytes.len() < MIN_KEY_BYTES {
            return Err(ResumeError::ShortKey(bytes.len()));
        }
        <Hmac<Sha256> as Mac>::new_from_slice(bytes)
            .map(Self)
            .map_err(|_| ResumeError::ShortKey(bytes.len()))
    }

    fn mac(&self) -> Hmac<Sha256> {
        self.0.clone()
    }
}

/// What a token carries.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Payload {
    /// The session's id.
    pub session_id: String,
    /// Identity of the control weights that built the state.
    pub weights: String,
    /// Issue time, ms since the Unix epoch.
    pub issued_ms: u64,
    /// The session's options.
    pub options: SessionOptions,
    /// Frames the session served.
    pub frames: u64,
    /// The servo state after the last answered frame.
    pub servo: ServoState,
}

/// Why a token was not accepted.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ResumeError {
    /// The configured key is too short.
    #[error("resume key of {0} bytes: at least {MIN_KEY_BYTES} are needed")]
    ShortKey(usize),
    /// Not a token of this format, or altered, or signed with another key.
    #[error("start.resume_token: not a valid token of this service (altered, or signed by replicas with another key)")]
    Invalid,
    /// Of another format version (issued by a replica of another release).
    #[error("start.resume_token: format version {0}, this replica reads version {TOKEN_VERSION}; resume on replicas of the same release, or start a new session")]
    OtherVersion(u8),
    /// Larger than any token the server issues.
    #[error("start.resume_token: {0} bytes (at most {MAX_TOKEN_BYTES})")]
    TooLarge(usize),
    /// Issued for another session.
    #[error("start.resume_token: issued for another session")]
    OtherSession,
    /// Issued by a server with other control weights.
    #[error("start.resume_token: issued with other control weights ({0}); resume on replicas that serve the same weights")]
    OtherWeights(String),
    /// Older than the session TTL.
    #[error(
        "start.resume_token: issued {0:.0} s ago, past the session TTL; the session has expired"
    )]
    Expired(f64),
}

/// The identity of a set of weight files a token binds: SHA-256 over their
/// names and hashes, 32 hex characters.
pub fn weights_id(files: &[phytac_models::phy_ldm::WeightFileInfo]) -> String {
    use sha2::Digest;
    let mut sorted: Vec<_> = files.iter().map(|f| (&f.name, &f.sha256)).collect();
    sorted.sort();
    let mut h = Sha256::new();
    for (name, sha) in sorted {
        h.update(name.as_bytes());
        h.update(b":");
        h.update(sha.as_bytes());
        h.update(b";");
    }
    h.finalize()
        .iter()
        .take(16)
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// Signs `payload` (its `issued_ms` set to now). One postcard encode and
/// one HMAC over under a kilobyte: microseconds.
pub fn issue(key: &ResumeKey, mut payload: Payload) -> Vec<u8> {
    payload.issued_ms = now_ms();
    sign(key, &payload)
}

/// The token of `payload` as it is.
fn sign(key: &ResumeKey, payload: &Payload) -> Vec<u8> {
    let mut token = vec![TOKEN_VERSION];
    // Encoding into a Vec fails only on allocation failure.
    token.extend(postcard::to_stdvec(payload).unwrap_or_default());
    let mut mac = key.mac();
    mac.update(&token);
    token.extend_from_slice(&mac.finalize().into_bytes());
    token
}

/// Checks a token for `session_id` on weights `weights`, no older than
/// `ttl`, and returns what it carries. The signature is checked before
/// anything in the token is read.
pub fn verify(
    key: &ResumeKey,
    token: &[u8],
    session_id: &str,
    weights: &str,
    ttl: Duration,
) -> Result<Payload, ResumeError> {
    if token.len() > MAX_TOKEN_BYTES {
        return Err(ResumeError::TooLarge(token.len()));
    }
    if token.len() < 1 + MAC_BYTES {
        return Err(ResumeError::Invalid);
    }
    let (signed, tag) = token.split_at(token.len() - MAC_BYTES);
    let mut mac = key.mac();
    mac.update(signed);
    mac.verify_slice(tag).map_err(|_| ResumeError::Invalid)?;
    // Signed, so the version byte is the issuing replica's own.
    if token[0] != TOKEN_VERSION {
        return Err(ResumeError::OtherVersion(token[0]));
    }
    let payload: Payload = postcard::from_bytes(&signed[1..]).map_err(|_| ResumeError::Invalid)?;
    if payload.session_id != session_id {
        return Err(ResumeError::OtherSession);
    }
    if payload.weights != weights {
        return Err(ResumeError::OtherWeights(payload.weights));
    }
    let age_s = now_ms().saturating_sub(payload.issued_ms) as f64 / 1e3;
    if age_s > ttl.as_secs_f64() {
        return Err(ResumeError::Expired(age_s));
    }
    Ok(payload)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::servo::controller::{Controller, ControllerConfig};
    use crate::servo::rls::RlsConfig;
    use nalgebra::DMatrix;

    fn payload() -> Payload {
        let controller = Controller::new(
            &DMatrix::identity(3, 3),
            &DMatrix::from_column_slice(3, 1, &[0.5, -0.25, 0.125]),
            ControllerConfig::default(),
            RlsConfig::default(),
        )
        .expect("controller");
        Payload {
            session_id: "abc".into(),
            weights: "w1".into(),
            issued_ms: 0,
            options: SessionOptions::default(),
            frames: 7,
            servo: ServoState::from_parts(vec![0.1, 0.2, 0.3], controller, Some(7)),
        }
    }

    fn key(byte: u8) -> ResumeKey {
        ResumeKey::new(&[byte; 32]).expect("key")
    }

    /// A token a replica of another release signed (its own version byte,
    /// its own layout) is refused for its version, not misread.
    #[test]
    fn a_token_of_another_version_is_refused_for_it() {
        let mut token = vec![TOKEN_VERSION - 1];
        token.extend(postcard::to_stdvec(&payload()).expect("encodes"));
        let mut mac = key(1).mac();
        mac.update(&token);
        token.extend_from_slice(&mac.finalize().into_bytes());
        let refused = verify(&key(1), &token, "abc", "w1", Duration::from_secs(300));
        assert_eq!(refused, Err(ResumeError::OtherVersion(TOKEN_VERSION - 1)));
    }

    /// A token gives back exactly the state it was issued with (bit for
    /// bit: f64s and the infinite default force limit included) to the
    /// same key, session and weights, and nothing to anyone else.
    #[test]
    fn a_token_round_trips_and_refuses_what_it_was_not_issued_for() {
        let ttl = Duration::from_secs(300);
        let token = issue(&key(1), payload());
        assert!(token.len() < 1024, "{} bytes", token.len());
        let back = verify(&key(1), &token, "abc", "w1", ttl).expect("valid");
        assert_eq!(back.servo, payload().servo);
        assert_eq!((back.frames, back.options), (7, SessionOptions::default()));
        assert_eq!(
            verify(&key(2), &token, "abc", "w1", ttl),
            Err(ResumeError::Invalid)
        );
        assert_eq!(
            verify(&key(1), &token, "abd", "w1", ttl),
            Err(ResumeError::OtherSession)
        );
        assert!(matches!(
            verify(&key(1), &token, "abc", "w2", ttl),
            Err(ResumeError::OtherWeights(_))
        ));
        for i in [0, 1, token.len() / 2, token.len() - 1] {
            let mut bad = token.clone();
            bad[i] ^= 0x01;
            assert_eq!(
                verify(&key(1), &bad, "abc", "w1", ttl),
                Err(ResumeError::Invalid),
                "byte {i}"
            );
        }
        assert_eq!(
            verify(&key(1), &token[..20], "abc", "w1", ttl),
            Err(ResumeError::Invalid)
        );
        assert_eq!(
            verify(&key(1), &[], "abc", "w1", ttl),
            Err(ResumeError::Invalid)
        );
        let old = sign(
            &key(1),
            &Payload {
                issued_ms: now_ms() - 400_000,
                ..payload()
            },
        );
        assert!(matches!(
            verify(&key(1), &old, "abc", "w1", ttl),
            Err(ResumeError::Expired(age)) if (399.0..410.0).contains(&age)
        ));
        assert!(ResumeKey::new(&[0; 31]).is_err());
    }
}
