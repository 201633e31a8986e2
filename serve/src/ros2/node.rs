//! The node: three threads around one state machine.
//!
//! * The **DDS thread** (a smol executor) receives images and instructions, validates and converts
//!   them, and drops them into the inbox: the newest frame replaces one not yet taken, a rejected
//!   input is logged and never counts as fresh.
//! * The **worker thread** owns the [`Policy`] and runs one inference at a time.
//! * The **control thread** (the caller of [`run`]) owns the [`Failsafe`] and the publishers: it starts
//!   an inference on the newest fresh frame when the worker is idle, at most once per control
//!   period; publishes each result as soon as it is ready (or a zero twist if the fail-safe says
//!   so); and at every control tick publishes a zero twist while stopped. On shutdown it publishes
//!   a last zero twist.
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Condvar, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use futures::{FutureExt, StreamExt};
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{Context, ContextOptions, Name, NodeName, NodeOptions, Publisher, QosProfile};
use tracing::{debug, error, info, warn};
use vla_runtime::image::RgbImage;
use vla_runtime::{Action, Device, Policy, PolicyOptions};

use super::convert::{gripper, image_from_msg, instruction_from_msg, raw_action, CommandScale};
use super::msgs::{Float32MultiArray, Float64, Image, RosType, StringMsg, Time, TwistStamped};
use super::params::NodeParams;
use crate::failsafe::{Failsafe, FailsafeConfig, StopReason, Verdict};

/// The longest the control thread sleeps between checks of the stop flag.
const POLL: Duration = Duration::from_millis(50);
/// After the shutdown zero twist, how long the node stays up so reliable delivery can finish.
const SHUTDOWN_LINGER: Duration = Duration::from_millis(300);

/// Errors that stop the node (everything else is logged and served through).
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("cannot load the policy: {0}")]
    Policy(#[from] vla_runtime::Error),
    #[error("ROS 2 setup failed: {0}")]
    Ros(String),
}

fn ros_err(what: &str, e: impl std::fmt::Debug) -> NodeError {
    NodeError::Ros(format!("{what}: {e:?}"))
}

/// Counters of what the node did, for logs, tests and benchmarks.
#[derive(Debug, Clone, Default)]
pub struct NodeStats {
    pub frames_accepted: u64,
    pub frames_rejected: u64,
    /// Accepted frames replaced by a newer one before they were inferred.
    pub frames_replaced: u64,
    /// Accepted frames that went stale before an inference could start.
    pub frames_stale: u64,
    pub instructions_accepted: u64,
    pub instructions_rejected: u64,
    pub inferences: u64,
    pub inference_failures: u64,
    pub actions_published: u64,
    pub stops_published: u64,
    pub receive_errors: u64,
    /// Wall time of each inference in ms, in order, when [`RunOptions::record_inference_times`] is on.
    pub inference_ms: Vec<f64>,
}

/// Options of [`run`] beyond the parameters.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Keep every inference's wall time in [`NodeStats::inference_ms`] (grows without bound: for
    /// benchmarks).
    pub record_inference_times: bool,
}

/// Loads the policy the parameters name, and warms it up when they give a warm-up instruction.
pub fn load_policy(p: &NodeParams) -> Result<Policy, NodeError> {
    let device: Device = p.device.parse()?;
    let options = PolicyOptions { unnorm_key: p.unnorm_key.clone(), ..PolicyOptions::default() }.libero(p.libero);
    let mut policy = Policy::load_with(&p.model_dir, device, options)?;
    if let Some(instruction) = &p.warm_up_instruction {
        policy.warm_up(instruction)?;
    }
    Ok(policy)
}

struct Frame {
    image: RgbImage,
    arrived: Instant,
    seq: u64,
}

struct Done {
    frame_arrived: Instant,
    seq: u64,
    result: Result<Action, String>,
    elapsed: Duration,
}

#[derive(Default)]
struct Inbox {
    frame: Option<Frame>,
    /// The newest instruction update: `Some(None)` clears it (a rejected instruction).
    instruction: Option<Option<Arc<str>>>,
    done: Option<Done>,
}

impl Inbox {
    fn is_empty(&self) -> bool {
        self.frame.is_none() && self.instruction.is_none() && self.done.is_none()
    }
}

struct Shared {
    inbox: Mutex<Inbox>,
    wake: Condvar,
    stats: Arc<Mutex<NodeStats>>,
}

impl Shared {
    fn post(&self, f: impl FnOnce(&mut Inbox)) {
        f(&mut self.inbox.lock().unwrap());
        self.wake.notify_one();
    }
    fn count(&self, f: impl FnOnce(&mut NodeStats)) {
        f(&mut self.stats.lock().unwrap());
    }
}

struct Outputs {
    twist: Publisher<TwistStamped>,
    gripper: Publisher<Float64>,
    action: Publisher<Float32MultiArray>,
    scale: CommandScale,
}

impl Outputs {
    fn act(&self, action: &Action) {
        let stamp = Time::now();
        if let Err(e) = self.twist.publish(self.scale.twist(action, stamp)) {
            error!("publishing the twist failed: {e:?}");
        }
        if let Err(e) = self.gripper.publish(gripper(action)) {
            error!("publishing the gripper command failed: {e:?}");
        }
        if let Err(e) = self.action.publish(raw_action(action)) {
            error!("publishing the raw action failed: {e:?}");
        }
    }
    fn stop(&self) {
        if let Err(e) = self.twist.publish(self.scale.zero_twist(Time::now())) {
            error!("publishing the zero twist failed: {e:?}");
        }
    }
}

fn topic_name(s: &str) -> Result<Name, NodeError> {
    Name::parse(s).map_err(|e| ros_err(&format!("topic name {s:?}"), e))
}

/// Runs the node until `stop` is set, then publishes a zero twist and returns. Errors are only
/// returned for setup failures; once running, every error is logged and the node keeps serving.
pub fn run(
    p: &NodeParams,
    policy: Policy,
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<NodeStats>>,
    opts: RunOptions,
) -> Result<(), NodeError> {
    let ctx = Context::with_options(ContextOptions::new().domain_id(p.domain_id))
        .map_err(|e| ros_err("creating the DDS participant", e))?;
    let mut node = ctx
        .new_node(
            NodeName::new(&p.namespace, &p.node_name).map_err(|e| ros_err("node name", e))?,
            NodeOptions::new().enable_rosout(false).start_parameter_services(false),
        )
        .map_err(|e| ros_err("creating the node", e))?;

    // Camera input: sensor-data QoS (best effort matches both best-effort and reliable cameras),
    // newest sample only.
    let sensor_qos = QosProfile::subscription_default().history(History::KeepLast { depth: 1 });
    // Commands and instructions: reliable, volatile (matches rclcpp's default publishers and
    // subscriptions, and MoveIt Servo's).
    let reliable = QosProfile::subscription_default()
        .reliability(Reliability::Reliable { when_full: WhenFull::Wait(Duration::from_millis(20)) })
        .durability(Durability::Volatile);
    let command_qos = reliable.clone().history(History::KeepLast { depth: 10 });
    let instruction_qos = reliable.history(History::KeepLast { depth: 1 });

    macro_rules! topic {
        ($name:expr, $t:ty, $qos:expr) => {
            node.create_topic(&topic_name($name)?, <$t>::type_name(), &$qos)
                .map_err(|e| ros_err(&format!("topic {}", $name), e))?
        };
    }
    let image_topic = topic!(&p.image_topic, Image, sensor_qos);
    let instruction_topic = topic!(&p.instruction_topic, StringMsg, instruction_qos);
    let twist_topic = topic!(&p.twist_topic, TwistStamped, command_qos);
    let gripper_topic = topic!(&p.gripper_topic, Float64, command_qos);
    let action_topic = topic!(&p.action_topic, Float32MultiArray, command_qos);

    let image_sub = node
        .create_subscription::<Image>(&image_topic, Some(sensor_qos))
        .map_err(|e| ros_err("image subscription", e))?;
    let instruction_sub = node
        .create_subscription::<StringMsg>(&instruction_topic, Some(instruction_qos))
        .map_err(|e| ros_err("instruction subscription", e))?;
    let out = Outputs {
        twist: node
            .create_publisher(&twist_topic, Some(command_qos.clone()))
            .map_err(|e| ros_err("twist publisher", e))?,
        gripper: node
            .create_publisher(&gripper_topic, Some(command_qos.clone()))
            .map_err(|e| ros_err("gripper publisher", e))?,
        action: node.create_publisher(&action_topic, Some(command_qos)).map_err(|e| ros_err("action publisher", e))?,
        scale: CommandScale {
            control_period: p.control_period,
            velocity_scale: p.velocity_scale,
            frame_id: p.frame_id.clone(),
        },
    };
    let spinner = node.spinner().map_err(|e| ros_err("spinner", e))?;

    let shared = Arc::new(Shared { inbox: Mutex::new(Inbox::default()), wake: Condvar::new(), stats });
    let dds_stop = Arc::new(AtomicBool::new(false));

    // DDS thread: receive, validate, convert, post.
    let dds = {
        let shared = shared.clone();
        let dds_stop = dds_stop.clone();
        thread::Builder::new()
            .name("vla-ros2-dds".into())
            .spawn(move || receive_loop(spinner, image_sub, instruction_sub, shared, dds_stop))
            .map_err(|e| ros_err("spawning the DDS thread", e))?
    };

    // Worker thread: inference.
    let (job_tx, job_rx) = mpsc::channel::<(Frame, Arc<str>)>();
    let worker = {
        let shared = shared.clone();
        let record = opts.record_inference_times;
        thread::Builder::new()
            .name("vla-ros2-infer".into())
            .spawn(move || infer_loop(policy, job_rx, shared, record))
            .map_err(|e| ros_err("spawning the inference thread", e))?
    };

    info!(
        node = %format!("{}/{}", p.namespace.trim_end_matches('/'), p.node_name),
        domain = p.domain_id,
        image = %p.image_topic,
        instruction = %p.instruction_topic,
        twist = %p.twist_topic,
        gripper = %p.gripper_topic,
        action = %p.action_topic,
        period_ms = p.control_period.as_secs_f64() * 1e3,
        watchdog_ms = p.watchdog_timeout.as_secs_f64() * 1e3,
        "vla-ros2-node serving"
    );

    control_loop(p, &shared, &out, &job_tx, &stop);

    // Shutdown: a last zero twist, time to deliver it, then tear down DDS in order
    // (subscriptions and publishers, node, context).
    out.stop();
    shared.count(|s| s.stops_published += 1);
    info!("shutdown: zero twist published");
    thread::sleep(SHUTDOWN_LINGER);
    drop(out);
    drop(node); // also tells the spinner to stop
    dds_stop.store(true, Ordering::SeqCst);
    if dds.join().is_err() {
        error!("the DDS thread panicked");
    }
    drop(job_tx);
    // The worker may be inside a long inference; it ends on its own, and is not waited for.
    drop(worker);
    drop(ctx);
    Ok(())
}

fn control_loop(
    p: &NodeParams,
    shared: &Shared,
    out: &Outputs,
    jobs: &mpsc::Sender<(Frame, Arc<str>)>,
    stop: &AtomicBool,
) {
    let period = p.control_period;
    let mut fs = Failsafe::new(FailsafeConfig { watchdog: p.watchdog_timeout, action_timeout: p.action_timeout });
    let mut instruction: Option<Arc<str>> = None;
    let mut pending: Option<Frame> = None;
    let mut busy = false;
    let mut next_start = Instant::now();
    let mut next_tick = Instant::now();
    let mut announced: Option<StopReason> = None;
    let mut announce = |reason: Option<StopReason>| {
        if reason != announced {
            match reason {
                Some(r @ (StopReason::InferenceFailed | StopReason::StaleResult | StopReason::StaleFrame)) => {
                    warn!(reason = %r, "output held at zero twist")
                }
                Some(r) => info!(reason = %r, "output held at zero twist"),
                None => info!("acting"),
            }
            announced = reason;
        }
    };

    while !stop.load(Ordering::SeqCst) {
        // Wait for input or the next deadline.
        let (frame, update, done) = {
            let mut inbox = shared.inbox.lock().unwrap();
            loop {
                if stop.load(Ordering::SeqCst) || !inbox.is_empty() {
                    break;
                }
                let now = Instant::now();
                let mut deadline = next_tick.min(now + POLL);
                if !busy && pending.is_some() && instruction.is_some() {
                    deadline = deadline.min(next_start);
                }
                if deadline <= now {
                    break;
                }
                inbox = shared.wake.wait_timeout(inbox, deadline - now).unwrap().0;
            }
            (inbox.frame.take(), inbox.instruction.take(), inbox.done.take())
        };
        if stop.load(Ordering::SeqCst) {
            break;
        }
        let now = Instant::now();
        if let Some(f) = frame {
            fs.frame_accepted(f.arrived);
            if let Some(old) = pending.replace(f) {
                debug!(seq = old.seq, "frame replaced by a newer one before inference");
                shared.count(|s| s.frames_replaced += 1);
            }
        }
        if let Some(u) = update {
            instruction = u;
        }
        if let Some(d) = done {
            busy = false;
            let verdict = fs.inference_done(d.frame_arrived, d.result.is_ok(), now);
            match (&d.result, verdict) {
                (Ok(action), Verdict::Act) => {
                    out.act(action);
                    shared.count(|s| s.actions_published += 1);
                    debug!(seq = d.seq, ms = d.elapsed.as_secs_f64() * 1e3, values = ?action.values, "action published");
                    announce(None);
                }
                (result, Verdict::Stop(reason)) => {
                    if let Err(e) = result {
                        error!(seq = d.seq, "inference failed: {e}");
                    } else {
                        warn!(seq = d.seq, ms = d.elapsed.as_secs_f64() * 1e3, "action discarded: {reason}");
                    }
                    out.stop();
                    shared.count(|s| s.stops_published += 1);
                    announce(Some(reason));
                }
                (Err(_), Verdict::Act) => unreachable!("a failed inference is never acted on"),
            }
        }
        // Start an inference on the newest fresh frame.
        if !busy {
            if let Some(f) = pending.take() {
                if !fs.is_fresh(f.arrived, now) {
                    debug!(seq = f.seq, "stale frame dropped");
                    shared.count(|s| s.frames_stale += 1);
                } else if let (Some(text), true) = (&instruction, now >= next_start) {
                    let arrived = f.arrived;
                    if jobs.send((f, text.clone())).is_ok() {
                        busy = true;
                        next_start = now + period;
                    } else {
                        error!("the inference thread is gone; holding at zero twist");
                        if let Verdict::Stop(reason) = fs.inference_done(arrived, false, now) {
                            out.stop();
                            shared.count(|s| s.stops_published += 1);
                            announce(Some(reason));
                        }
                    }
                } else {
                    pending = Some(f);
                }
            }
        }
        // The control tick.
        if now >= next_tick {
            let reason = fs.tick(now, instruction.is_some());
            if reason.is_some() {
                out.stop();
                shared.count(|s| s.stops_published += 1);
            }
            announce(reason);
            next_tick += period;
            if next_tick <= now {
                next_tick = now + period;
            }
        }
    }
    fs.shutdown();
}

fn infer_loop(mut policy: Policy, jobs: mpsc::Receiver<(Frame, Arc<str>)>, shared: Arc<Shared>, record: bool) {
    for (frame, instruction) in jobs {
        let t0 = Instant::now();
        let result = match catch_unwind(AssertUnwindSafe(|| policy.predict(&frame.image, &instruction))) {
            Ok(Ok(a)) => Ok(a),
            Ok(Err(e)) => Err(e.to_string()),
            Err(panic) => Err(format!(
                "inference panicked: {}",
                panic
                    .downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| panic.downcast_ref::<&str>().copied())
                    .unwrap_or("?")
            )),
        };
        let elapsed = t0.elapsed();
        shared.count(|s| {
            s.inferences += 1;
            if result.is_err() {
                s.inference_failures += 1;
            }
            if record {
                s.inference_ms.push(elapsed.as_secs_f64() * 1e3);
            }
        });
        let done = Done { frame_arrived: frame.arrived, seq: frame.seq, result, elapsed };
        shared.post(|inbox| inbox.done = Some(done));
    }
}

fn receive_loop(
    spinner: ros2_client::Spinner,
    image_sub: ros2_client::Subscription<Image>,
    instruction_sub: ros2_client::Subscription<StringMsg>,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
) {
    let ex = smol::LocalExecutor::new();
    ex.spawn(async move {
        if let Err(e) = spinner.spin().await {
            error!("ROS 2 spinner stopped: {e:?}");
        }
    })
    .detach();
    let mut seq = 0u64;
    smol::block_on(ex.run(async {
        let images = image_sub.async_stream();
        let instructions = instruction_sub.async_stream();
        futures::pin_mut!(images, instructions);
        while !stop.load(Ordering::SeqCst) {
            let tick = FutureExt::fuse(smol::Timer::after(POLL));
            futures::pin_mut!(tick);
            futures::select! {
                m = images.next() => match m {
                    Some(Ok((msg, _info))) => {
                        seq += 1;
                        let arrived = Instant::now();
                        let desc = format!("{}x{} {}", msg.width, msg.height, msg.encoding.chars().take(32).collect::<String>());
                        match image_from_msg(msg) {
                            Ok(image) => {
                                shared.count(|s| s.frames_accepted += 1);
                                let frame = Frame { image, arrived, seq };
                                shared.post(|inbox| inbox.frame = Some(frame));
                            }
                            Err(e) => {
                                shared.count(|s| s.frames_rejected += 1);
                                warn!(seq, image = %desc, "rejected image: {e}");
                            }
                        }
                    }
                    Some(Err(e)) => {
                        shared.count(|s| s.receive_errors += 1);
                        warn!("receiving an image failed: {e:?}");
                    }
                    None => break,
                },
                m = instructions.next() => match m {
                    Some(Ok((msg, _info))) => match instruction_from_msg(&msg.data) {
                        Ok(text) => {
                            shared.count(|s| s.instructions_accepted += 1);
                            info!(instruction = %shorten(&text, 160), bytes = text.len(), "new instruction");
                            shared.post(|inbox| inbox.instruction = Some(Some(text.into())));
                        }
                        Err(e) => {
                            shared.count(|s| s.instructions_rejected += 1);
                            warn!("rejected instruction: {e}; holding until a valid one arrives");
                            shared.post(|inbox| inbox.instruction = Some(None));
                        }
                    },
                    Some(Err(e)) => {
                        shared.count(|s| s.receive_errors += 1);
                        warn!("receiving an instruction failed: {e:?}");
                    }
                    None => break,
                },
                _ = tick => {}
            }
        }
    }));
}

/// At most `max` bytes of `s` (on a char boundary), with an ellipsis when cut.
fn shorten(s: &str, max: usize) -> String {
    if s.len() <= max {
        return s.to_string();
    }
    let mut end = max;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &s[..end])
}
