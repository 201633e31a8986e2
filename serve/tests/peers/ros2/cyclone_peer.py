#!/usr/bin/env python3
"""Eclipse Cyclone DDS peer (PyPI cyclonedds==11.0.1) for the vla-ros2-node interop tests.

Speaks the ROS 2 conventions (topic prefix `rt/`, type names `pkg::msg::dds_::Name_`, XCDR1) the
same way rmw_cyclonedds_cpp does, and runs a script of steps read from a file (one per line):

    topic <role> <ros-name>            role: image instruction twist gripper action
    image_qos best_effort|reliable
    timeout_ms <n>                     how long to wait for a response before re-sending (default 10000)
    connect                            wait until every endpoint matched, then the 300 ms grace
    instruction <text...>              publish an instruction (the rest of the line, may be empty)
    instruction_repeat <n> <char>      publish an instruction of n times char
    image <enc> <w> <h> <step> <src> expect
                                       publish a frame, wait for its twist + gripper + raw action
    image <enc> <w> <h> <step> <src> none <ms>
                                       publish a frame, check that no action follows within ms
    sleep <ms>
    watchdog <max_ms>                  wait for the first zero twist after the last action
    stream <enc> <w> <h> <step> <src> <hz> <max_s>
                                       publish frames at hz until the node leaves (or max_s);
                                       prints `streaming` once 3 actions came back
    <src> is a file of raw bytes, or zeros:<n>.

Prints one line per step to stdout (flushed), parsed by serve/tests/ros2_interop.rs:
    action <i> retries <r> rtt_ms <x> twist <6 floats> stamp <sec> <nsec> frame <id> gripper <g> raw <n> <n floats>
    none <i> ok|got_action zero_ms <x>  (delay from the frame to the first zero twist after it, or -1)
    watchdog_ms <x>             (time from the last frame sent to the first zero twist after it)
    stream actions <n> last_twist_zero <0|1> node_gone <0|1> twists <n>
    done
Floats are printed with repr(): exact round trip of the received values.
"""
import sys
import time
from dataclasses import dataclass

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import float32, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    header: Header
    twist: Twist


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str


@dataclass
class Float64(IdlStruct, typename="std_msgs::msg::dds_::Float64_"):
    data: float64


@dataclass
class MultiArrayDimension(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayDimension_"):
    label: str
    size: uint32
    stride: uint32


@dataclass
class MultiArrayLayout(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayLayout_"):
    dim: sequence[MultiArrayDimension]
    data_offset: uint32


@dataclass
class Float32MultiArray(IdlStruct, typename="std_msgs::msg::dds_::Float32MultiArray_"):
    layout: MultiArrayLayout
    data: sequence[float32]


XCDR1 = Policy.DataRepresentation(use_cdrv0_representation=True)
RELIABLE = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.Durability.Volatile,
               Policy.History.KeepLast(10), XCDR1)
BEST_EFFORT = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(1), XCDR1)


def out(*parts):
    print(*parts, flush=True)


def fail(msg):
    out("error", msg)
    sys.exit(1)


def load_src(src):
    if src.startswith("zeros:"):
        return bytes(int(src[6:]))
    with open(src, "rb") as f:
        return f.read()


def fmt(x):
    return repr(float(x))


class Peer:
    def __init__(self, domain):
        self.dp = DomainParticipant(domain)
        self.topics = {}
        self.image_qos = BEST_EFFORT
        self.timeout = 10.0
        self.twists = []  # (recv_time, msg)
        self.grippers = []
        self.actions = []
        self.last_action_twist_idx = -1
        self.last_frame_sent = None
        self.n_action = 0
        self.n_none = 0

    def connect(self):
        t = self.topics
        self.w_image = DataWriter(self.dp, Topic(self.dp, "rt" + t["image"], Image), qos=self.image_qos)
        self.w_instr = DataWriter(self.dp, Topic(self.dp, "rt" + t["instruction"], String), qos=RELIABLE)
        self.r_twist = DataReader(self.dp, Topic(self.dp, "rt" + t["twist"], TwistStamped), qos=RELIABLE)
        self.r_grip = DataReader(self.dp, Topic(self.dp, "rt" + t["gripper"], Float64), qos=RELIABLE)
        self.r_action = DataReader(self.dp, Topic(self.dp, "rt" + t["action"], Float32MultiArray), qos=RELIABLE)
        deadline = time.monotonic() + 20
        while True:
            counts = [w.get_publication_matched_status().current_count for w in (self.w_image, self.w_instr)] + [
                r.get_subscription_matched_status().current_count for r in (self.r_twist, self.r_grip, self.r_action)
            ]
            if all(c > 0 for c in counts):
                break
            if time.monotonic() > deadline:
                fail(f"no match with the node within 20 s: {counts}")
            time.sleep(0.01)
        # The remote side may not have matched our writers yet (SEDP runs each way separately).
        time.sleep(0.3)
        self.poll()

    def poll(self):
        now = time.monotonic()
        for s in self.r_twist.take(N=1000):
            if isinstance(s, TwistStamped):
                self.twists.append((now, s))
        for s in self.r_grip.take(N=1000):
            if isinstance(s, Float64):
                self.grippers.append((now, s))
        for s in self.r_action.take(N=1000):
            if isinstance(s, Float32MultiArray):
                self.actions.append((now, s))

    @staticmethod
    def is_zero(tw):
        v = tw.twist
        return all(x == 0.0 for x in (v.linear.x, v.linear.y, v.linear.z, v.angular.x, v.angular.y, v.angular.z))

    def node_present(self):
        return self.r_twist.get_subscription_matched_status().current_count > 0

    def make_image(self, enc, w, h, step, src):
        sec = int(time.time())
        return Image(
            header=Header(stamp=Time(sec=sec, nanosec=0), frame_id="camera"),
            height=int(h), width=int(w), encoding=enc, is_bigendian=0, step=int(step), data=load_src(src),
        )

    def send_image(self, msg):
        self.w_image.write(msg)
        self.last_frame_sent = time.monotonic()

    def image_expect(self, msg):
        retries = 0
        while True:
            n_t = len([1 for _, t in self.twists if not self.is_zero(t)])
            n_g, n_a = len(self.grippers), len(self.actions)
            t0 = time.monotonic()
            self.send_image(msg)
            while time.monotonic() - t0 < self.timeout:
                self.poll()
                nonzero = [t for _, t in self.twists if not self.is_zero(t)]
                if len(nonzero) > n_t and len(self.grippers) > n_g and len(self.actions) > n_a:
                    rtt = (self.actions[n_a][0] - t0) * 1e3
                    tw, g, a = nonzero[n_t], self.grippers[n_g][1], self.actions[n_a][1]
                    v = tw.twist
                    self.last_action_twist_idx = len(self.twists) - 1
                    out(
                        "action", self.n_action, "retries", retries, "rtt_ms", f"{rtt:.3f}",
                        "twist", *(fmt(x) for x in (v.linear.x, v.linear.y, v.linear.z, v.angular.x, v.angular.y, v.angular.z)),
                        "stamp", tw.header.stamp.sec, tw.header.stamp.nanosec, "frame", tw.header.frame_id or "-",
                        "gripper", fmt(g.data), "raw", len(a.data), *(fmt(x) for x in a.data),
                    )
                    self.n_action += 1
                    return
                time.sleep(0.0005)
            retries += 1
            if retries > 3:
                fail(f"no response to frame {self.n_action} after {retries} tries")

    def image_none(self, msg, ms):
        n_a, n_t = len(self.actions), len(self.twists)
        self.send_image(msg)
        t0 = self.last_frame_sent
        while time.monotonic() - t0 < ms / 1e3:
            self.poll()
            time.sleep(0.002)
        zeros = [t for t, tw in self.twists[n_t:] if self.is_zero(tw)]
        zero_ms = f"{(zeros[0] - t0) * 1e3:.3f}" if zeros else "-1"
        out("none", self.n_none, "ok" if len(self.actions) == n_a else "got_action", "zero_ms", zero_ms)
        self.n_none += 1

    def watchdog(self, max_ms):
        start_idx = self.last_action_twist_idx + 1
        t_ref = self.last_frame_sent
        deadline = time.monotonic() + max_ms / 1e3
        while time.monotonic() < deadline:
            self.poll()
            for t_recv, tw in self.twists[start_idx:]:
                if self.is_zero(tw):
                    out("watchdog_ms", f"{(t_recv - t_ref) * 1e3:.3f}")
                    return
            time.sleep(0.001)
        fail(f"no zero twist within {max_ms} ms after the last frame")

    def stream(self, msg, hz, max_s):
        n_a0, n_t0 = len(self.actions), len(self.twists)
        t0 = time.monotonic()
        gone_at = None
        announced = False
        while time.monotonic() - t0 < max_s:
            if not announced and len(self.actions) - n_a0 >= 3:
                out("streaming")  # acting on the stream: the test may stop the node now
                announced = True
            self.send_image(msg)
            t_next = time.monotonic() + 1.0 / hz
            while time.monotonic() < t_next:
                self.poll()
                time.sleep(0.001)
            if not self.node_present():
                gone_at = gone_at or time.monotonic()
                if time.monotonic() - gone_at > 0.5:
                    break
        self.poll()
        twists = self.twists[n_t0:]
        last_zero = 1 if twists and self.is_zero(twists[-1][1]) else 0
        out("stream", "actions", len(self.actions) - n_a0, "last_twist_zero", last_zero,
            "node_gone", 0 if gone_at is None else 1, "twists", len(twists))


def main():
    if len(sys.argv) != 3:
        fail("usage: cyclone_peer.py DOMAIN SCRIPT")
    peer = Peer(int(sys.argv[1]))
    with open(sys.argv[2], encoding="utf-8") as f:
        lines = f.read().splitlines()
    for line in lines:
        if not line.strip() or line.startswith("#"):
            continue
        cmd, _, rest = line.partition(" ")
        a = rest.split()
        if cmd == "topic":
            peer.topics[a[0]] = a[1]
        elif cmd == "image_qos":
            peer.image_qos = RELIABLE if a[0] == "reliable" else BEST_EFFORT
        elif cmd == "timeout_ms":
            peer.timeout = int(a[0]) / 1e3
        elif cmd == "connect":
            peer.connect()
            out("connected")
        elif cmd == "instruction":
            peer.w_instr.write(String(data=rest))
        elif cmd == "instruction_repeat":
            peer.w_instr.write(String(data=a[1] * int(a[0])))
        elif cmd == "image":
            msg = peer.make_image(*a[:5])
            if a[5] == "expect":
                peer.image_expect(msg)
            else:
                peer.image_none(msg, int(a[6]))
        elif cmd == "sleep":
            t_end = time.monotonic() + int(a[0]) / 1e3
            while time.monotonic() < t_end:
                peer.poll()
                time.sleep(0.002)
        elif cmd == "watchdog":
            peer.watchdog(int(a[0]))
        elif cmd == "stream":
            peer.stream(peer.make_image(*a[:5]), float(a[5]), float(a[6]))
        else:
            fail(f"unknown step {cmd!r}")
    out("done")


if __name__ == "__main__":
    main()
