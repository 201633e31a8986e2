//! The Rust side of a controller: fill a loaned [`VlaFrame`] in place and ask the server.

use std::mem::MaybeUninit;
use std::ptr::addr_of_mut;
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::server::{iox_config, service_name, IpcError, ServiceNames};
use super::wire::{VlaAction, VlaFrame, FRAME_MAGIC, MAX_IMAGE_BYTES, MAX_INSTRUCTION_BYTES};

/// What to put in a frame. Lengths are declared as given; bytes beyond a field's capacity are not
/// copied, so an over-long `data` or `instruction` arrives as a frame the server rejects
/// (`Truncated`, `InstructionTooLong`): useful for tests.
#[derive(Debug, Clone, Copy)]
pub struct FrameSpec<'a> {
    pub request_id: u64,
    pub stamp_ns: u64,
    pub width: u32,
    pub height: u32,
    /// One of [`super::wire::encoding`].
    pub encoding: u32,
    /// 0: tightly packed.
    pub stride: u32,
    pub data: &'a [u8],
    pub instruction: &'a str,
}

/// Writes `spec` into a loaned, uninitialised frame without building it on the stack. Only the
/// header, the instruction bytes and the image bytes are written (the rest of the 8 MB stays as
/// it was), so a 224×224 frame costs one 150 KB copy.
pub fn write_frame(dst: &mut MaybeUninit<VlaFrame>, spec: &FrameSpec) {
    let p = dst.as_mut_ptr();
    let ilen = spec.instruction.len().min(MAX_INSTRUCTION_BYTES);
    let dlen = spec.data.len().min(MAX_IMAGE_BYTES);
    // SAFETY: `p` points to a properly aligned, writable VlaFrame-sized slot; every field written is
    // plain old data and the copies stay inside their arrays.
    unsafe {
        addr_of_mut!((*p).request_id).write(spec.request_id);
        addr_of_mut!((*p).stamp_ns).write(spec.stamp_ns);
        addr_of_mut!((*p).magic).write(FRAME_MAGIC);
        addr_of_mut!((*p).width).write(spec.width);
        addr_of_mut!((*p).height).write(spec.height);
        addr_of_mut!((*p).encoding).write(spec.encoding);
        addr_of_mut!((*p).stride).write(spec.stride);
        addr_of_mut!((*p).data_len).write(u32::try_from(spec.data.len()).unwrap_or(u32::MAX));
        addr_of_mut!((*p).instruction_len).write(u32::try_from(spec.instruction.len()).unwrap_or(u32::MAX));
        addr_of_mut!((*p).reserved).write(0);
        std::ptr::copy_nonoverlapping(spec.instruction.as_ptr(), addr_of_mut!((*p).instruction) as *mut u8, ilen);
        std::ptr::copy_nonoverlapping(spec.data.as_ptr(), addr_of_mut!((*p).data) as *mut u8, dlen);
    }
}

/// A request-response client of the policy service.
pub struct IpcClient {
    // Field order = drop order: ports before the node.
    client: Client<ipc::Service, VlaFrame, (), VlaAction, ()>,
    node: Node<ipc::Service>,
}

impl IpcClient {
    /// Opens `<service_prefix>/policy` (the server must have created it).
    pub fn open(
        service_prefix: &str,
        iox_prefix: Option<&str>,
        iox_root: Option<&std::path::Path>,
    ) -> Result<Self, IpcError> {
        let cfg = iox_config(iox_prefix, iox_root)?;
        let node = NodeBuilder::new().config(&cfg).create::<ipc::Service>().map_err(IpcError::setup("node"))?;
        let names = ServiceNames::with_prefix(service_prefix);
        let svc = node
            .service_builder(&service_name(&names.request_response)?)
            .request_response::<VlaFrame, VlaAction>()
            .open()
            .map_err(IpcError::setup("open request-response service"))?;
        let client = svc.client_builder().create().map_err(IpcError::setup("client port"))?;
        Ok(IpcClient { client, node })
    }

    /// Sends one frame and waits (polling every `poll`) for the answer, at most `timeout`.
    pub fn request(&self, spec: &FrameSpec, timeout: Duration, poll: Duration) -> Result<VlaAction, IpcError> {
        let mut req = self.client.loan_uninit().map_err(IpcError::io("loan request"))?;
        write_frame(req.payload_mut(), spec);
        // SAFETY: write_frame initialised every field a server reads; `data` and `instruction`
        // beyond the declared lengths are never read.
        let pending = unsafe { req.assume_init() }.send().map_err(IpcError::io("send request"))?;
        let t0 = Instant::now();
        loop {
            if let Some(resp) = pending.receive().map_err(IpcError::io("receive response"))? {
                return Ok(*resp.payload());
            }
            if t0.elapsed() > timeout {
                return Err(IpcError::Timeout(timeout));
            }
            if poll.is_zero() {
                std::hint::spin_loop();
            } else {
                std::thread::sleep(poll);
            }
        }
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
}

/// A streaming controller: publishes frames, subscribes to actions.
pub struct IpcStreamClient {
    publisher: Publisher<ipc::Service, VlaFrame, ()>,
    subscriber: Subscriber<ipc::Service, VlaAction, ()>,
    node: Node<ipc::Service>,
}

impl IpcStreamClient {
    pub fn open(
        service_prefix: &str,
        iox_prefix: Option<&str>,
        iox_root: Option<&std::path::Path>,
    ) -> Result<Self, IpcError> {
        let cfg = iox_config(iox_prefix, iox_root)?;
        let node = NodeBuilder::new().config(&cfg).create::<ipc::Service>().map_err(IpcError::setup("node"))?;
        let names = ServiceNames::with_prefix(service_prefix);
        let frames = node
            .service_builder(&service_name(&names.frames)?)
            .publish_subscribe::<VlaFrame>()
            .open()
            .map_err(IpcError::setup("open frame service"))?;
        let actions = node
            .service_builder(&service_name(&names.actions)?)
            .publish_subscribe::<VlaAction>()
            .open()
            .map_err(IpcError::setup("open action service"))?;
        let publisher = frames.publisher_builder().create().map_err(IpcError::setup("frame publisher"))?;
        let subscriber = actions.subscriber_builder().create().map_err(IpcError::setup("action subscriber"))?;
        Ok(IpcStreamClient { publisher, subscriber, node })
    }

    pub fn publish(&self, spec: &FrameSpec) -> Result<(), IpcError> {
        let mut sample = self.publisher.loan_uninit().map_err(IpcError::io("loan frame"))?;
        write_frame(sample.payload_mut(), spec);
        // SAFETY: see IpcClient::request.
        unsafe { sample.assume_init() }.send().map_err(IpcError::io("publish frame"))?;
        Ok(())
    }

    /// The next published action, if one is waiting.
    pub fn try_receive(&self) -> Result<Option<VlaAction>, IpcError> {
        Ok(self.subscriber.receive().map_err(IpcError::io("receive action"))?.map(|s| *s.payload()))
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
}
