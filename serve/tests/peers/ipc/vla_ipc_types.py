"""ctypes mirrors of vla-serve's iceoryx2 wire types (serve/src/ipc/wire.rs).

iceoryx2 matches payloads by type name, size and alignment: keep the field order, the types and
the `type_name()` strings identical to the Rust side. The interop test checks the layout.
"""

import ctypes

FRAME_MAGIC = int.from_bytes(b"VLA1", "little")
MAX_IMAGE_BYTES = 1920 * 1080 * 4
MAX_INSTRUCTION_BYTES = 1024
MAX_MESSAGE_BYTES = 256
ACTION_DIM = 7

ENCODINGS = {"rgb8": 1, "bgr8": 2, "rgba8": 3, "bgra8": 4, "mono8": 5}
BYTES_PER_PIXEL = {1: 3, 2: 3, 3: 4, 4: 4, 5: 1}

STATUS = {
    0: "ok",
    1: "bad_encoding",
    2: "size_mismatch",
    3: "empty_image",
    4: "image_too_large",
    5: "empty_instruction",
    6: "instruction_too_long",
    7: "bad_instruction",
    8: "truncated",
    9: "bad_magic",
    10: "inference_failed",
    11: "stale",
    12: "internal",
}
STATUS_CODE = {v: k for k, v in STATUS.items()}


class VlaFrame(ctypes.Structure):
    """Request (request-response) and frame (publish-subscribe): 8 295 472 bytes, align 8."""

    _fields_ = [
        ("request_id", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_uint64),
        ("magic", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("encoding", ctypes.c_uint32),
        ("stride", ctypes.c_uint32),
        ("data_len", ctypes.c_uint32),
        ("instruction_len", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("instruction", ctypes.c_uint8 * MAX_INSTRUCTION_BYTES),
        ("data", ctypes.c_uint8 * MAX_IMAGE_BYTES),
    ]

    @staticmethod
    def type_name() -> str:
        return "VlaFrame"


class VlaAction(ctypes.Structure):
    """Response (request-response) and action (publish-subscribe): 392 bytes, align 8."""

    _fields_ = [
        ("request_id", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("inference_ns", ctypes.c_uint64),
        ("server_ns", ctypes.c_uint64),
        ("values", ctypes.c_double * ACTION_DIM),
        ("tokens", ctypes.c_uint32 * ACTION_DIM),
        ("status", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
        ("message_len", ctypes.c_uint32),
        ("message", ctypes.c_uint8 * MAX_MESSAGE_BYTES),
    ]

    @staticmethod
    def type_name() -> str:
        return "VlaAction"


def layout() -> dict:
    """Sizes, alignments and offsets, compared with Rust's by the test."""
    return {
        "frame_size": ctypes.sizeof(VlaFrame),
        "frame_align": ctypes.alignment(VlaFrame),
        "frame_offsets": {name: getattr(VlaFrame, name).offset for name, _ in VlaFrame._fields_},
        "action_size": ctypes.sizeof(VlaAction),
        "action_align": ctypes.alignment(VlaAction),
        "action_offsets": {name: getattr(VlaAction, name).offset for name, _ in VlaAction._fields_},
    }


def fill_frame(frame, *, request_id, width, height, encoding, stride, data, instruction,
               data_len=None, instruction_len=None, magic=FRAME_MAGIC, stamp_ns=0):
    """Writes a frame in place (`frame` is the ctypes view into the loaned shared memory).

    `data` is anything with the buffer protocol (a numpy array, bytes); `instruction` is bytes.
    Only the bytes that fit are copied; the declared lengths default to the real ones but can be
    overridden to build malformed frames.
    """
    if hasattr(data, "ctypes"):  # a numpy array: copy straight from its buffer
        assert data.flags["C_CONTIGUOUS"], "pass np.ascontiguousarray(...)"
        src, total = data.ctypes.data, data.nbytes
    else:
        data = bytes(data)
        src, total = data, len(data)
    n = min(total, MAX_IMAGE_BYTES)
    m = min(len(instruction), MAX_INSTRUCTION_BYTES)
    frame.request_id = request_id
    frame.stamp_ns = stamp_ns
    frame.magic = magic
    frame.width = width
    frame.height = height
    frame.encoding = encoding
    frame.stride = stride
    frame.data_len = total if data_len is None else data_len
    frame.instruction_len = len(instruction) if instruction_len is None else instruction_len
    frame.reserved = 0
    if m:
        ctypes.memmove(ctypes.addressof(frame.instruction), instruction, m)
    if n:
        ctypes.memmove(ctypes.addressof(frame.data), src, n)


def action_dict(a) -> dict:
    """Copies a VlaAction view out of shared memory into plain Python values."""
    n = min(a.message_len, MAX_MESSAGE_BYTES)
    return {
        "request_id": a.request_id,
        "stamp_ns": a.stamp_ns,
        "seq": a.seq,
        "inference_ns": a.inference_ns,
        "server_ns": a.server_ns,
        "values": list(a.values),
        "tokens": list(a.tokens),
        "status": a.status,
        "status_name": STATUS.get(a.status, f"unknown({a.status})"),
        "action_dim": a.action_dim,
        "message": bytes(a.message[:n]).decode("utf-8", "replace"),
    }
