//! The policy server: one thread, one iceoryx2 node, serving
//! - `<prefix>/policy`: request-response, [`VlaFrame`] → [`VlaAction`];
//! - `<prefix>/frames` → `<prefix>/actions`: publish-subscribe for controllers that stream frames.
//!   The newest waiting frame wins (older ones are counted as dropped); every action carries a
//!   sequence number. The stream follows the shared rules of [`crate::failsafe`]: when nothing was
//!   published for a watchdog period and the fail-safe says stop (no frame yet, no fresh frame, last
//!   inference failed) a zero action with status [`Status::Stale`] is published, once per period; an
//!   action whose frame went stale during the inference is replaced by a `Stale` stop; and one last
//!   `Stale` stop goes out on shutdown.
//!
//! Every malformed frame, every policy error and every caught panic is answered with an error
//! status and zero values; the server then goes on with the next frame. A client that dies with a
//! request in flight costs one failed send, logged.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path as StdPath;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use tracing::{debug, info, warn};
use vla_runtime::image::RgbImage;
use vla_runtime::{Action, Policy};

use super::wire::{decode_frame, Status, VlaAction, VlaFrame, ACTION_DIM};
use crate::failsafe::{Failsafe, FailsafeConfig, StopReason, Verdict};

/// Setup or transport failure of the IPC layer (never a per-frame problem: those are statuses).
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("iceoryx2 setup: {what}: {msg}")]
    Setup { what: &'static str, msg: String },
    #[error("iceoryx2: {what}: {msg}")]
    Io { what: &'static str, msg: String },
    #[error("invalid {what} `{value}`: {msg}")]
    Name { what: &'static str, value: String, msg: String },
    #[error("no response within {0:?}")]
    Timeout(Duration),
}

impl IpcError {
    pub(crate) fn setup<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> IpcError {
        move |e| IpcError::Setup { what, msg: format!("{e:?}") }
    }
    pub(crate) fn io<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> IpcError {
        move |e| IpcError::Io { what, msg: format!("{e:?}") }
    }
}

/// The three service names under one prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    pub request_response: String,
    pub frames: String,
    pub actions: String,
}

impl ServiceNames {
    pub fn with_prefix(prefix: &str) -> Self {
        let p = prefix.trim_end_matches('/');
        ServiceNames {
            request_response: format!("{p}/policy"),
            frames: format!("{p}/frames"),
            actions: format!("{p}/actions"),
        }
    }
}

pub(crate) fn service_name(s: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(s).map_err(|e| IpcError::Name { what: "service name", value: s.into(), msg: format!("{e:?}") })
}

/// iceoryx2's global config, with the resource prefix (iceoryx2's "domain": every shared-memory
/// file and service directory entry starts with it) and the root path overridden when given.
pub fn iox_config(iox_prefix: Option<&str>, iox_root: Option<&StdPath>) -> Result<Config, IpcError> {
    let mut cfg = Config::global_config().clone();
    if let Some(p) = iox_prefix {
        cfg.global.prefix = FileName::new(p.as_bytes()).map_err(|e| IpcError::Name {
            what: "iceoryx2 prefix",
            value: p.into(),
            msg: format!("{e:?}"),
        })?;
    }
    if let Some(r) = iox_root {
        let s = r.to_string_lossy();
        let path = iceoryx2::prelude::Path::new(s.as_bytes()).map_err(|e| IpcError::Name {
            what: "iceoryx2 root path",
            value: s.to_string(),
            msg: format!("{e:?}"),
        })?;
        cfg.global.set_root_path(&path);
    }
    Ok(cfg)
}

/// Server options (the binary's flags).
#[derive(Debug, Clone)]
pub struct IpcOptions {
    /// Service names are `<service_prefix>/policy`, `/frames`, `/actions`.
    pub service_prefix: String,
    /// iceoryx2 resource prefix (`global.prefix`); `None` keeps the config's (`iox2_`).
    pub iox_prefix: Option<String>,
    /// iceoryx2 root path; `None` keeps the config's.
    pub iox_root: Option<std::path::PathBuf>,
    /// Publish-subscribe: a zero [`Status::Stale`] action after this long without a frame.
    pub watchdog: Duration,
    /// Sleep between polls when idle (0: spin with `yield`).
    pub poll: Duration,
    pub request_response: bool,
    pub publish_subscribe: bool,
}

impl Default for IpcOptions {
    fn default() -> Self {
        IpcOptions {
            service_prefix: "vla".into(),
            iox_prefix: None,
            iox_root: None,
            watchdog: Duration::from_millis(500),
            poll: Duration::from_micros(100),
            request_response: true,
            publish_subscribe: true,
        }
    }
}

/// What the server computes with: a [`Policy`], or a stand-in in tests.
pub trait Predict {
    fn predict(&mut self, image: &RgbImage, instruction: &str) -> vla_runtime::Result<Action>;
}

impl Predict for Policy {
    fn predict(&mut self, image: &RgbImage, instruction: &str) -> vla_runtime::Result<Action> {
        Policy::predict(self, image, instruction)
    }
}

/// Counters, logged at exit.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ServerStats {
    pub requests: u64,
    pub request_errors: u64,
    pub frames: u64,
    pub frame_errors: u64,
    /// Frames overtaken by a newer one before the server got to them.
    pub frames_dropped: u64,
    pub stale_published: u64,
    /// Responses that could not be delivered (client gone).
    pub send_failures: u64,
    pub receive_failures: u64,
}

/// A bound server. Field order = drop order: ports before services before the node.
pub struct IpcServer {
    rr: Option<Server<ipc::Service, VlaFrame, (), VlaAction, ()>>,
    frames: Option<Subscriber<ipc::Service, VlaFrame, ()>>,
    actions: Option<Publisher<ipc::Service, VlaAction, ()>>,
    node: Node<ipc::Service>,
    opts: IpcOptions,
    names: ServiceNames,
    rr_seq: u64,
    pub_seq: u64,
    /// The stream's fail-safe state (watchdog, stale results, shutdown).
    failsafe: Failsafe,
    last_published: Instant,
    stats: ServerStats,
}

impl IpcServer {
    /// Creates (or opens) the services and the ports.
    pub fn bind(opts: IpcOptions) -> Result<Self, IpcError> {
        let cfg = iox_config(opts.iox_prefix.as_deref(), opts.iox_root.as_deref())?;
        let node = NodeBuilder::new()
            .config(&cfg)
            .name(&NodeName::new("vla-ipc-server").map_err(IpcError::setup("node name"))?)
            .create::<ipc::Service>()
            .map_err(IpcError::setup("node"))?;
        let names = ServiceNames::with_prefix(&opts.service_prefix);
        let mut rr = None;
        if opts.request_response {
            let svc = node
                .service_builder(&service_name(&names.request_response)?)
                .request_response::<VlaFrame, VlaAction>()
                .max_servers(1)
                .open_or_create()
                .map_err(IpcError::setup("request-response service"))?;
            rr = Some(svc.server_builder().create().map_err(IpcError::setup("server port"))?);
        }
        let (mut frames, mut actions) = (None, None);
        if opts.publish_subscribe {
            // 8 MB frames: keep the publishers' segments small (2 subscribers × 2 buffered).
            let fsvc = node
                .service_builder(&service_name(&names.frames)?)
                .publish_subscribe::<VlaFrame>()
                .max_publishers(2)
                .max_subscribers(2)
                .subscriber_max_buffer_size(2)
                .history_size(0)
                .enable_safe_overflow(true)
                .open_or_create()
                .map_err(IpcError::setup("frame service"))?;
            frames = Some(fsvc.subscriber_builder().create().map_err(IpcError::setup("frame subscriber"))?);
            let asvc = node
                .service_builder(&service_name(&names.actions)?)
                .publish_subscribe::<VlaAction>()
                .max_publishers(1)
                .open_or_create()
                .map_err(IpcError::setup("action service"))?;
            actions = Some(asvc.publisher_builder().create().map_err(IpcError::setup("action publisher"))?);
        }
        info!(
            request_response = %names.request_response,
            frames = %names.frames,
            actions = %names.actions,
            iox_prefix = ?opts.iox_prefix,
            watchdog_ms = opts.watchdog.as_millis() as u64,
            "iceoryx2 services bound"
        );
        let failsafe = Failsafe::new(FailsafeConfig::new(opts.watchdog));
        Ok(IpcServer {
            rr,
            frames,
            actions,
            node,
            opts,
            names,
            rr_seq: 0,
            pub_seq: 0,
            failsafe,
            last_published: Instant::now(),
            stats: ServerStats::default(),
        })
    }

    pub fn names(&self) -> &ServiceNames {
        &self.names
    }

    pub fn stats(&self) -> &ServerStats {
        &self.stats
    }

    /// Serves until `stop` is set or the process gets SIGINT/SIGTERM (through iceoryx2's node
    /// signal handling). Never returns early for a bad frame.
    pub fn run(&mut self, policy: &mut dyn Predict, stop: &AtomicBool) -> ServerStats {
        let mut last_cleanup = Instant::now();
        while !stop.load(Ordering::Relaxed) {
            let mut busy = self.serve_one_request(policy);
            if self.serve_newest_frame(policy) {
                busy = true;
            }
            // Heartbeat of the stream: when nothing was published for a watchdog period, ask the
            // fail-safe; it says stop (no frame yet, stale frame, failed inference): publish it.
            if self.actions.is_some() && self.last_published.elapsed() >= self.opts.watchdog {
                let now = Instant::now();
                match self.failsafe.tick(now, true) {
                    Some(reason) => {
                        let msg = format!("{reason} (watchdog {} ms)", self.opts.watchdog.as_millis());
                        self.publish_stale(&msg);
                    }
                    None => self.last_published = now,
                }
            }
            if last_cleanup.elapsed() > Duration::from_secs(1) {
                // Releases what crashed peers left behind (their nodes and ports).
                let _ = self.node.try_cleanup_dead_nodes();
                last_cleanup = Instant::now();
            }
            if !busy {
                if let Err(e) = self.node.wait(self.opts.poll) {
                    info!(reason = ?e, "termination requested");
                    break;
                }
            }
        }
        if self.actions.is_some() {
            let reason = self.failsafe.shutdown();
            self.publish_stale(&format!("{reason}: server stopping"));
        }
        info!(stats = ?self.stats, "iceoryx2 server stopped");
        self.stats.clone()
    }

    /// Takes and answers at most one request. Returns whether there was one.
    fn serve_one_request(&mut self, policy: &mut dyn Predict) -> bool {
        let Some(server) = &self.rr else { return false };
        let active = match server.receive() {
            Ok(Some(a)) => a,
            Ok(None) => return false,
            Err(e) => {
                self.stats.receive_failures += 1;
                warn!(error = ?e, "receiving a request failed");
                return false;
            }
        };
        self.stats.requests += 1;
        let mut resp = handle_frame(policy, active.payload());
        if resp.status != Status::Ok.code() {
            self.stats.request_errors += 1;
        }
        self.rr_seq += 1;
        resp.seq = self.rr_seq;
        if !active.is_connected() {
            self.stats.send_failures += 1;
            warn!(request_id = resp.request_id, "client disconnected before its response; dropped");
            return true;
        }
        if let Err(e) = active.send_copy(resp) {
            self.stats.send_failures += 1;
            warn!(request_id = resp.request_id, error = ?e, "sending a response failed (client gone?)");
        }
        true
    }

    /// Takes every waiting frame, answers the newest. Returns whether there was one.
    fn serve_newest_frame(&mut self, policy: &mut dyn Predict) -> bool {
        let Some(sub) = &self.frames else { return false };
        let mut newest = None;
        let mut n = 0u64;
        loop {
            match sub.receive() {
                Ok(Some(s)) => {
                    n += 1;
                    newest = Some(s);
                }
                Ok(None) => break,
                Err(e) => {
                    self.stats.receive_failures += 1;
                    warn!(error = ?e, "receiving a frame failed");
                    break;
                }
            }
        }
        let Some(sample) = newest else { return false };
        let arrived = Instant::now();
        self.stats.frames += 1;
        self.stats.frames_dropped += n - 1;
        let mut resp = handle_frame(policy, sample.payload());
        drop(sample);
        // The shared fail-safe rules: a frame that passed validation counts as fresh input, and an
        // action whose frame went stale during the inference is replaced by a stop.
        let status = Status::from_code(resp.status);
        if matches!(status, Some(Status::Ok | Status::InferenceFailed | Status::Internal)) {
            self.failsafe.frame_accepted(arrived);
            let now = Instant::now();
            if let Verdict::Stop(reason) = self.failsafe.inference_done(arrived, status == Some(Status::Ok), now) {
                if reason == StopReason::StaleResult {
                    let age = now.saturating_duration_since(arrived);
                    let msg = format!(
                        "{reason}: result discarded ({} ms after the frame arrived; watchdog {} ms)",
                        age.as_millis(),
                        self.opts.watchdog.as_millis()
                    );
                    warn!(request_id = resp.request_id, msg, "stale result");
                    let mut stop = VlaAction::failure(Status::Stale, &msg);
                    (stop.request_id, stop.stamp_ns, stop.inference_ns, stop.server_ns) =
                        (resp.request_id, resp.stamp_ns, resp.inference_ns, resp.server_ns);
                    resp = stop;
                }
            }
        }
        if resp.status != Status::Ok.code() {
            self.stats.frame_errors += 1;
        }
        self.publish(&mut resp);
        true
    }

    fn publish_stale(&mut self, msg: &str) {
        let mut a = VlaAction::failure(Status::Stale, msg);
        self.stats.stale_published += 1;
        debug!(msg, "publishing a stale zero action");
        self.publish(&mut a);
    }

    fn publish(&mut self, a: &mut VlaAction) {
        let Some(p) = &self.actions else { return };
        self.pub_seq += 1;
        a.seq = self.pub_seq;
        self.last_published = Instant::now();
        if let Err(e) = p.send_copy(*a) {
            self.stats.send_failures += 1;
            warn!(error = ?e, "publishing an action failed");
        }
    }
}

/// Validates, converts, predicts; every failure becomes an error status with zero values.
pub fn handle_frame(policy: &mut dyn Predict, frame: &VlaFrame) -> VlaAction {
    let t0 = Instant::now();
    let (request_id, stamp_ns) = (frame.request_id, frame.stamp_ns);
    let mut resp = match decode_frame(frame) {
        Err(r) => {
            warn!(request_id, status = %r.status, msg = %r.message, "rejected frame");
            VlaAction::failure(r.status, &r.message)
        }
        Ok(d) => {
            let t1 = Instant::now();
            let result = catch_unwind(AssertUnwindSafe(|| policy.predict(&d.image, d.instruction)));
            let inference_ns = t1.elapsed().as_nanos() as u64;
            let mut r = match result {
                Ok(Ok(a)) if a.values.len() == ACTION_DIM && a.tokens.len() == ACTION_DIM => {
                    VlaAction::ok(&a.values, &a.tokens)
                }
                Ok(Ok(a)) => {
                    let msg =
                        format!("the policy returned a {}-D action; the wire carries {ACTION_DIM}", a.values.len());
                    warn!(request_id, msg, "inference failed");
                    VlaAction::failure(Status::InferenceFailed, &msg)
                }
                Ok(Err(e)) => {
                    warn!(request_id, error = %e, "inference failed");
                    VlaAction::failure(Status::InferenceFailed, &e.to_string())
                }
                Err(panic) => {
                    let what = panic
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "non-string panic payload".into());
                    warn!(request_id, panic = %what, "inference panicked; serving on");
                    VlaAction::failure(Status::Internal, &format!("panic during inference: {what}"))
                }
            };
            r.inference_ns = inference_ns;
            r
        }
    };
    resp.request_id = request_id;
    resp.stamp_ns = stamp_ns;
    resp.server_ns = t0.elapsed().as_nanos() as u64;
    resp
}
