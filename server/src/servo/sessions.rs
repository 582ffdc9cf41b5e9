//! Servo sessions: the goal a grasp servos toward and its safety options,
//! kept per session id with a cap on their number and an idle TTL.
//!
//! A session is opened by PredictTactileGoal (or by a ServoStart carrying a
//! goal image) and ends with CloseSession or when idle longer than the TTL.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use std::time::{Duration, Instant};
use tokio::sync::Notify;

use phytac_image::RgbImage;
use rand::Rng;

use super::state::ServoState;
use super::SessionOptions;

/// The goal of a session.
#[derive(Debug, Clone)]
pub struct Goal {
    /// x̂_s at model resolution.
    pub image: RgbImage,
}

/// One session's state.
#[derive(Debug, Clone)]
pub struct Session {
    /// Its goal image, until the first stream encodes it into the servo
    /// state; `None` for a session resumed from a token, whose servo state
    /// carries the goal latent.
    pub goal: Option<Goal>,
    /// Its options.
    pub options: SessionOptions,
    /// Frames served.
    pub frames: u64,
    /// Last time a call touched it.
    pub last_used: Instant,
    /// The servo state, from the first ServoStep on; kept while no stream
    /// is attached, so a reconnecting stream continues.
    pub servo: Option<ServoState>,
    /// A ServoStep stream is attached.
    pub streaming: bool,
    /// Set while a stream is attached: notified when a newer stream takes
    /// the session over ([`SessionStore::request_handover`]), which ends
    /// the attached one so that it hands its state back.
    pub handover: Option<Arc<Notify>>,
}

/// Why a session operation failed.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum SessionError {
    /// The table holds its maximum.
    #[error("session table full ({0} sessions); close sessions or retry later")]
    Full(usize),
    /// No session has this id (never opened, closed or expired).
    #[error("no session {0:?} on this replica (never opened, closed, idle past its TTL, or served by another replica: reconnect with its latest resume_token)")]
    NotFound(String),
    /// Another ServoStep stream drives this session.
    #[error(
        "session {0:?} already has a ServoStep stream; end it, or reconnect with start.take_over"
    )]
    Busy(String),
    /// The id is longer than any id this server hands out: not echoed, so
    /// an error never carries a caller's string of unbounded size.
    #[error("session_id of {0} bytes is no session id (at most {MAX_SESSION_ID_BYTES} bytes: send the id PredictTactileGoal or ServoStep returned)")]
    BadId(usize),
}

/// Longest session id a caller may send, bytes. The server's own ids are 32
/// hex characters; the margin lets a later id format grow.
pub const MAX_SESSION_ID_BYTES: usize = 128;

/// The error for an id the table does not hold: [`SessionError::NotFound`]
/// echoing it when it could be an id, [`SessionError::BadId`] otherwise.
fn missing(id: &str) -> SessionError {
    if id.len() > MAX_SESSION_ID_BYTES {
        SessionError::BadId(id.len())
    } else {
        SessionError::NotFound(id.to_string())
    }
}

/// The session table. All operations take one short lock, O(1), except
/// [`SessionStore::evict_idle`], O(sessions).
#[derive(Debug)]
pub struct SessionStore {
    sessions: Mutex<HashMap<String, Session>>,
    max_sessions: usize,
    ttl: Duration,
}

impl SessionStore {
    /// A table of at most `max_sessions`, evicting after `ttl` idle.
    pub fn new(max_sessions: usize, ttl: Duration) -> Self {
        Self {
            sessions: Mutex::new(HashMap::new()),
            max_sessions,
            ttl,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Session>> {
        // A panic while holding the lock cannot leave a half-written entry
        // (every critical section is a single map operation), so a poisoned
        // lock is still consistent.
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Opens a session with a fresh random id (128 bits, hex).
    pub fn open(&self, goal: Goal, options: SessionOptions) -> Result<String, SessionError> {
        self.insert(goal, options, false)
    }

    /// Opens a session with a stream already attached (a ServoStart that
    /// carries its own goal); returns its id and its state.
    pub fn open_attached(
        &self,
        goal: Goal,
        options: SessionOptions,
    ) -> Result<(String, Session), SessionError> {
        let id = self.insert(goal, options, true)?;
        let session = self.get(&id)?;
        Ok((id, session))
    }

    fn insert(
        &self,
        goal: Goal,
        options: SessionOptions,
        streaming: bool,
    ) -> Result<String, SessionError> {
        let id = format!("{:032x}", rand::rng().random::<u128>());
        let mut map = self.lock();
        if map.len() >= self.max_sessions {
            return Err(SessionError::Full(self.max_sessions));
        }
        map.insert(
            id.clone(),
            Session {
                goal: Some(goal),
                options,
                frames: 0,
                last_used: Instant::now(),
                servo: None,
                streaming,
                handover: streaming.then(|| Arc::new(Notify::new())),
            },
        );
        Ok(id)
    }

    /// Attaches a stream: a copy of the session's state, now marked
    /// streaming. [`SessionError::Busy`] when a stream is attached already.
    pub fn attach(&self, id: &str) -> Result<Session, SessionError> {
        let mut map = self.lock();
        let s = map.get_mut(id).ok_or_else(|| missing(id))?;
        if s.streaming {
            return Err(SessionError::Busy(id.to_string()));
        }
        s.streaming = true;
        s.handover = Some(Arc::new(Notify::new()));
        s.last_used = Instant::now();
        Ok(s.clone())
    }

    /// Asks the stream attached to `id`, if any, to end and hand its state
    /// back, so that a newer stream can attach (a robot reconnecting
    /// before the keepalive noticed its old connection died). O(1).
    pub fn request_handover(&self, id: &str) -> Result<(), SessionError> {
        let map = self.lock();
        let s = map.get(id).ok_or_else(|| missing(id))?;
        if let Some(h) = s.handover.as_ref().filter(|_| s.streaming) {
            h.notify_one();
        }
        Ok(())
    }

    /// Attaches a stream to session `id` with the state of a resume token
    /// (`frames` served, `servo` after its last frame): opens the session,
    /// attached, when this table lacks it; when it holds it without a
    /// stream, keeps whichever state has served the later step (the
    /// session may have moved to another replica and back).
    /// [`SessionError::Busy`] when a stream is attached, `Full` when a new
    /// entry does not fit.
    pub fn attach_resumed(
        &self,
        id: &str,
        options: SessionOptions,
        frames: u64,
        servo: ServoState,
    ) -> Result<Session, SessionError> {
        let mut map = self.lock();
        if let Some(s) = map.get_mut(id) {
            if s.streaming {
                return Err(SessionError::Busy(id.to_string()));
            }
            let local = s.servo.as_ref().and_then(ServoState::last_step);
            if servo.last_step() > local {
                s.servo = Some(servo);
                s.frames = frames;
                s.options = options;
            }
            s.streaming = true;
            s.handover = Some(Arc::new(Notify::new()));
            s.last_used = Instant::now();
            return Ok(s.clone());
        }
        if id.len() > MAX_SESSION_ID_BYTES {
            return Err(SessionError::BadId(id.len()));
        }
        if map.len() >= self.max_sessions {
            return Err(SessionError::Full(self.max_sessions));
        }
        let session = Session {
            goal: None,
            options,
            frames,
            last_used: Instant::now(),
            servo: Some(servo),
            streaming: true,
            handover: Some(Arc::new(Notify::new())),
        };
        map.insert(id.to_string(), session.clone());
        Ok(session)
    }

    /// Records one more frame served by an attached stream, touching the
    /// idle clock. [`SessionError::NotFound`] once the session was closed
    /// or evicted.
    pub fn touch_frame(&self, id: &str) -> Result<(), SessionError> {
        let mut map = self.lock();
        let s = map.get_mut(id).ok_or_else(|| missing(id))?;
        s.frames += 1;
        s.last_used = Instant::now();
        Ok(())
    }

    /// Detaches a stream, keeping its servo state for a reconnect. A
    /// session closed meanwhile stays closed.
    pub fn detach(&self, id: &str, servo: Option<ServoState>) {
        if let Some(s) = self.lock().get_mut(id) {
            s.streaming = false;
            s.handover = None;
            s.last_used = Instant::now();
            if servo.is_some() {
                s.servo = servo;
            }
        }
    }

    /// Sessions with a stream attached.
    pub fn streaming(&self) -> usize {
        self.lock().values().filter(|s| s.streaming).count()
    }

    /// Ends a session; returns the frames it served.
    pub fn close(&self, id: &str) -> Result<u64, SessionError> {
        self.lock()
            .remove(id)
            .map(|s| s.frames)
            .ok_or_else(|| missing(id))
    }

    /// A copy of a session's state, touching its idle clock.
    pub fn get(&self, id: &str) -> Result<Session, SessionError> {
        let mut map = self.lock();
        let s = map.get_mut(id).ok_or_else(|| missing(id))?;
        s.last_used = Instant::now();
        Ok(s.clone())
    }

    /// Live sessions.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    /// True when no session is live.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Removes sessions idle for longer than the TTL at `now` (a stream
    /// that sends no frame for a TTL counts as idle); returns how many.
    pub fn evict_idle(&self, now: Instant) -> usize {
        let mut map = self.lock();
        let before = map.len();
        map.retain(|_, s| now.saturating_duration_since(s.last_used) <= self.ttl);
        before - map.len()
    }

    /// The idle TTL.
    pub fn ttl(&self) -> Duration {
        self.ttl
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn goal() -> Goal {
        Goal {
            image: RgbImage {
                width: 1,
                height: 1,
                data: vec![0, 0, 0],
            },
        }
    }

    /// An id no longer than an id could be is echoed in NOT_FOUND; a longer
    /// one is refused by its length alone, so the message stays short.
    #[test]
    fn unknown_ids_are_echoed_only_when_they_could_be_ids() {
        let store = SessionStore::new(4, Duration::from_secs(60));
        let short = "f".repeat(MAX_SESSION_ID_BYTES);
        assert_eq!(
            store.close(&short),
            Err(SessionError::NotFound(short.clone()))
        );
        let long = "x".repeat(20_000);
        for err in [
            store.close(&long).err(),
            store.attach(&long).err(),
            store.get(&long).err(),
            store.touch_frame(&long).err(),
        ] {
            assert_eq!(err, Some(SessionError::BadId(20_000)));
            let message = err.map(|e| e.to_string()).unwrap_or_default();
            assert!(message.len() < 200, "{} bytes", message.len());
        }
    }

    #[test]
    fn one_stream_per_session_and_state_survives_detach() {
        let store = SessionStore::new(4, Duration::from_secs(60));
        let a = store.open(goal(), SessionOptions::default()).expect("a");
        assert!(store.attach(&a).expect("attach").streaming);
        assert_eq!(store.attach(&a).err(), Some(SessionError::Busy(a.clone())));
        assert_eq!(store.streaming(), 1);
        store.touch_frame(&a).expect("touch");
        store.detach(&a, None);
        assert_eq!(store.streaming(), 0);
        let s = store.attach(&a).expect("reattach");
        assert_eq!(s.frames, 1);
        assert_eq!(store.close(&a), Ok(1));
        assert!(matches!(
            store.touch_frame(&a),
            Err(SessionError::NotFound(_))
        ));
        store.detach(&a, None);
        assert!(store.is_empty());
        let (b, s) = store
            .open_attached(goal(), SessionOptions::default())
            .expect("b");
        assert!(s.streaming);
        assert_eq!(store.attach(&b).err(), Some(SessionError::Busy(b)));
    }

    #[test]
    fn cap_close_and_ttl() {
        let store = SessionStore::new(2, Duration::from_millis(50));
        let a = store.open(goal(), SessionOptions::default()).expect("a");
        let _b = store.open(goal(), SessionOptions::default()).expect("b");
        assert_eq!(
            store.open(goal(), SessionOptions::default()),
            Err(SessionError::Full(2))
        );
        assert_eq!(store.close(&a), Ok(0));
        assert!(matches!(store.close(&a), Err(SessionError::NotFound(_))));
        assert_eq!(store.len(), 1);
        assert_eq!(store.evict_idle(Instant::now()), 0);
        assert_eq!(
            store.evict_idle(Instant::now() + Duration::from_millis(100)),
            1
        );
        assert!(store.is_empty());
    }
}
