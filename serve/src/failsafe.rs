//! Fail-safe rules shared by the serving paths: when the output is a motion command and when it is a
//! stop (a zero twist, a zero velocity, "hold").
//!
//! The rules never let an arm act on a stale frame or a failed inference:
//!
//! * A frame is **fresh** while its arrival is at most `watchdog` old. Only fresh frames are inferred,
//!   and an action is only published when its frame is *still* fresh once the inference is done
//!   (a slow inference on an old frame is discarded).
//! * At every control tick, the output is a stop while the newest accepted frame is older than the
//!   watchdog (or there never was one), while there is no valid instruction, and after a failed or
//!   discarded inference until the next good action. Stops repeat at every tick; a stream of stops
//!   holds the arm.
//! * Optionally (`action_timeout`), an action that is not followed by another one within that time is
//!   followed by a stop, so a velocity command is never applied for longer than intended.
//! * On shutdown, the last output is a stop.
//!
//! The type is transport-agnostic: it takes `Instant`s and booleans and answers with a [`Verdict`];
//! the caller publishes. It holds no clock, thread or buffer, so every rule is unit-tested here.
//!
//! ```
//! use std::time::{Duration, Instant};
//! use vla_serve::failsafe::{Failsafe, FailsafeConfig, StopReason, Verdict};
//!
//! let t0 = Instant::now();
//! let mut fs = Failsafe::new(FailsafeConfig::new(Duration::from_millis(500)));
//! assert_eq!(fs.tick(t0, true), Some(StopReason::NoFrame)); // nothing seen yet: hold
//! fs.frame_accepted(t0);
//! assert!(fs.is_fresh(t0, t0 + Duration::from_millis(100)));
//! assert_eq!(fs.inference_done(t0, true, t0 + Duration::from_millis(100)), Verdict::Act);
//! assert_eq!(fs.tick(t0 + Duration::from_millis(200), true), None); // acting: nothing extra
//! assert_eq!(fs.tick(t0 + Duration::from_millis(600), true), Some(StopReason::StaleFrame));
//! ```
use std::time::{Duration, Instant};

/// The fail-safe parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FailsafeConfig {
    /// The longest time since the newest accepted frame arrived during which the output may move the
    /// arm; also the longest age of a frame that may be inferred or whose action may be published.
    pub watchdog: Duration,
    /// When set, an action not followed by another within this time is followed by a stop.
    pub action_timeout: Option<Duration>,
}

impl FailsafeConfig {
    /// The watchdog alone (no action timeout).
    pub fn new(watchdog: Duration) -> Self {
        FailsafeConfig { watchdog, action_timeout: None }
    }
}

/// Why the output is a stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// No frame was accepted yet.
    NoFrame,
    /// The newest accepted frame is older than the watchdog.
    StaleFrame,
    /// There is no valid instruction.
    NoInstruction,
    /// The last inference failed.
    InferenceFailed,
    /// The last inference finished after its frame went stale; its action was discarded.
    StaleResult,
    /// The last action is older than the action timeout and no new one followed.
    ActionExpired,
    /// The serving process is stopping.
    Shutdown,
}

impl StopReason {
    /// A short name for logs and status messages.
    pub fn as_str(self) -> &'static str {
        match self {
            StopReason::NoFrame => "no frame yet",
            StopReason::StaleFrame => "no fresh frame within the watchdog",
            StopReason::NoInstruction => "no valid instruction",
            StopReason::InferenceFailed => "inference failed",
            StopReason::StaleResult => "frame went stale during inference",
            StopReason::ActionExpired => "action timed out",
            StopReason::Shutdown => "shutdown",
        }
    }
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What to do with a finished inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Publish the action.
    Act,
    /// Publish a stop instead.
    Stop(StopReason),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Acting { since: Instant },
    Stopped(StopReason),
}

/// The fail-safe state machine (see the module docs).
#[derive(Debug, Clone)]
pub struct Failsafe {
    cfg: FailsafeConfig,
    newest_frame: Option<Instant>,
    state: State,
    shutdown: bool,
}

impl Failsafe {
    /// Starts stopped, with no frame.
    pub fn new(cfg: FailsafeConfig) -> Self {
        Failsafe { cfg, newest_frame: None, state: State::Stopped(StopReason::NoFrame), shutdown: false }
    }

    pub fn config(&self) -> &FailsafeConfig {
        &self.cfg
    }

    /// Records a frame that passed validation, by its arrival time (rejected frames must not be
    /// recorded: they do not count as fresh input).
    pub fn frame_accepted(&mut self, arrived: Instant) {
        if self.newest_frame.is_none_or(|t| arrived > t) {
            self.newest_frame = Some(arrived);
        }
    }

    /// Whether a frame that arrived at `arrived` may still be inferred or acted on at `now`.
    pub fn is_fresh(&self, arrived: Instant, now: Instant) -> bool {
        now.saturating_duration_since(arrived) <= self.cfg.watchdog
    }

    /// The verdict on an inference of the frame that arrived at `frame_arrived`, finished at `now`
    /// (`ok`: it produced an action). Also moves the state: an `Act` starts acting, a stop holds.
    pub fn inference_done(&mut self, frame_arrived: Instant, ok: bool, now: Instant) -> Verdict {
        let verdict = if self.shutdown {
            Verdict::Stop(StopReason::Shutdown)
        } else if !ok {
            Verdict::Stop(StopReason::InferenceFailed)
        } else if !self.is_fresh(frame_arrived, now) {
            Verdict::Stop(StopReason::StaleResult)
        } else {
            Verdict::Act
        };
        self.state = match verdict {
            Verdict::Act => State::Acting { since: now },
            Verdict::Stop(r) => State::Stopped(r),
        };
        verdict
    }

    /// The periodic check, at every control tick: `Some(reason)` means publish a stop now.
    /// `has_instruction`: a valid instruction is set.
    pub fn tick(&mut self, now: Instant, has_instruction: bool) -> Option<StopReason> {
        let reason = if self.shutdown {
            Some(StopReason::Shutdown)
        } else {
            match self.newest_frame {
                None => Some(StopReason::NoFrame),
                Some(t) if !self.is_fresh(t, now) => Some(StopReason::StaleFrame),
                Some(_) if !has_instruction => Some(StopReason::NoInstruction),
                Some(_) => match self.state {
                    State::Stopped(r) => Some(r),
                    State::Acting { since } => match self.cfg.action_timeout {
                        Some(d) if now.saturating_duration_since(since) > d => Some(StopReason::ActionExpired),
                        _ => None,
                    },
                },
            }
        };
        if let Some(r) = reason {
            self.state = State::Stopped(match (self.state, r) {
                // A failure stays the reason while the inputs are fine, so logs name the cause.
                (State::Stopped(prev), _) if prev == r => prev,
                _ => r,
            });
        }
        reason
    }

    /// Enters shutdown: every later verdict and tick is a stop. Returns the reason to publish.
    pub fn shutdown(&mut self) -> StopReason {
        self.shutdown = true;
        self.state = State::Stopped(StopReason::Shutdown);
        StopReason::Shutdown
    }

    /// `None` while acting, else why the output is stopped.
    pub fn stopped(&self) -> Option<StopReason> {
        match self.state {
            State::Acting { .. } => None,
            State::Stopped(r) => Some(r),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: Duration = Duration::from_millis(500);

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    #[test]
    fn starts_stopped_without_a_frame() {
        let t0 = Instant::now();
        let mut fs = Failsafe::new(FailsafeConfig::new(W));
        assert_eq!(fs.stopped(), Some(StopReason::NoFrame));
        assert_eq!(fs.tick(t0, true), Some(StopReason::NoFrame));
        assert_eq!(fs.tick(t0 + ms(10_000), true), Some(StopReason::NoFrame));
    }

    #[test]
    fn fresh_frame_acts_and_watchdog_stops() {
        let t0 = Instant::now();
        let mut fs = Failsafe::new(FailsafeConfig::new(W));
        fs.frame_accepted(t0);
        // Fresh but not inferred yet: still stopped (no action was ever published).
        assert_eq!(fs.tick(t0 + ms(10), true), Some(StopReason::NoFrame));
        assert_eq!(fs.inference_done(t0, true, t0 + ms(50)), Verdict::Act);
        assert_eq!(fs.stopped(), None);
        assert_eq!(fs.tick(t0 + ms(100), true), None);
        assert_eq!(fs.tick(t0 + W, true), None, "exactly the watchdog is still fresh");
        assert_eq!(fs.tick(t0 + W + ms(1), true), Some(StopReason::StaleFrame));
        assert_eq!(fs.tick(t0 + W + ms(100), true), Some(StopReason::StaleFrame), "stops repeat");
        // A new frame plus its action resumes.
        let t1 = t0 + ms(700);
        fs.frame_accepted(t1);
        assert_eq!(fs.tick(t1 + ms(1), true), Some(StopReason::StaleFrame), "held until an action");
        assert_eq!(fs.inference_done(t1, true, t1 + ms(20)), Verdict::Act);
        assert_eq!(fs.tick(t1 + ms(30), true), None);
    }

    #[test]
    fn failures_and_stale_results_stop_until_the_next_action() {
        let t0 = Instant::now();
        let mut fs = Failsafe::new(FailsafeConfig::new(W));
        fs.frame_accepted(t0);
        assert_eq!(fs.inference_done(t0, true, t0 + ms(10)), Verdict::Act);
        assert_eq!(fs.inference_done(t0, false, t0 + ms(20)), Verdict::Stop(StopReason::InferenceFailed));
        assert_eq!(fs.tick(t0 + ms(30), true), Some(StopReason::InferenceFailed));
        assert_eq!(fs.tick(t0 + ms(40), true), Some(StopReason::InferenceFailed));
        // An inference that outlives its frame's freshness is discarded.
        let t1 = t0 + ms(100);
        fs.frame_accepted(t1);
        assert_eq!(fs.inference_done(t1, true, t1 + W + ms(1)), Verdict::Stop(StopReason::StaleResult));
        let t2 = t1 + ms(50);
        fs.frame_accepted(t2);
        assert_eq!(fs.inference_done(t2, true, t2 + ms(10)), Verdict::Act);
        assert_eq!(fs.tick(t2 + ms(20), true), None);
    }

    #[test]
    fn older_frames_do_not_refresh_the_watchdog() {
        let t0 = Instant::now();
        let mut fs = Failsafe::new(FailsafeConfig::new(W));
        fs.frame_accepted(t0 + ms(100));
        fs.frame_accepted(t0); // out of order: ignored
        fs.inference_done(t0 + ms(100), true, t0 + ms(110));
        assert_eq!(fs.tick(t0 + ms(600), true), None);
        assert_eq!(fs.tick(t0 + ms(601), true), Some(StopReason::StaleFrame));
        assert!(fs.is_fresh(t0, t0 + W));
        assert!(!fs.is_fresh(t0, t0 + W + ms(1)));
        assert!(fs.is_fresh(t0 + ms(5), t0), "a frame from the future is fresh");
    }

    #[test]
    fn no_instruction_stops() {
        let t0 = Instant::now();
        let mut fs = Failsafe::new(FailsafeConfig::new(W));
        fs.frame_accepted(t0);
        fs.inference_done(t0, true, t0 + ms(10));
        assert_eq!(fs.tick(t0 + ms(20), false), Some(StopReason::NoInstruction));
        assert_eq!(fs.stopped(), Some(StopReason::NoInstruction));
        assert_eq!(fs.tick(t0 + ms(30), true), Some(StopReason::NoInstruction), "held until an action");
    }

    #[test]
    fn action_timeout() {
        let t0 = Instant::now();
        let cfg = FailsafeConfig { watchdog: W, action_timeout: Some(ms(100)) };
        let mut fs = Failsafe::new(cfg);
        fs.frame_accepted(t0);
        fs.inference_done(t0, true, t0 + ms(10));
        assert_eq!(fs.tick(t0 + ms(110), true), None);
        assert_eq!(fs.tick(t0 + ms(111), true), Some(StopReason::ActionExpired));
        assert_eq!(fs.inference_done(t0, true, t0 + ms(120)), Verdict::Act);
        assert_eq!(fs.tick(t0 + ms(130), true), None);
    }

    #[test]
    fn shutdown_is_final() {
        let t0 = Instant::now();
        let mut fs = Failsafe::new(FailsafeConfig::new(W));
        fs.frame_accepted(t0);
        fs.inference_done(t0, true, t0 + ms(10));
        assert_eq!(fs.shutdown(), StopReason::Shutdown);
        assert_eq!(fs.tick(t0 + ms(20), true), Some(StopReason::Shutdown));
        assert_eq!(fs.inference_done(t0, true, t0 + ms(30)), Verdict::Stop(StopReason::Shutdown));
        assert_eq!(fs.stopped(), Some(StopReason::Shutdown));
    }
}
