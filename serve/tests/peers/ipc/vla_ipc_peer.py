#!/usr/bin/env python3
"""iceoryx2 peer for vla-serve's interop tests, written against the official `iceoryx2` Python
package (PyPI, same release as the Rust crate: 0.10.0). Run by serve/tests/ipc_interop.rs.

Modes (each bounded by --deadline-s; exit status 0 means every check passed):
  version              print the iceoryx2 package version; fail unless it equals --expect
  layout               print the ctypes layout as JSON (compared with the Rust structs)
  client   MANIFEST    valid frames in every encoding (built with numpy from the manifest's RGB
                       images) must get exactly the expected action; every malformed frame must get
                       its error status and zero values, and the next valid frame must still work
  hang     MANIFEST    loan (and, with --send, send) a full-HD request, print SENT/LOANED, sleep:
                       the test kills this process mid-request
  soak     MANIFEST    --count sequential requests: no lost responses, every action exact
  bench    MANIFEST    --count requests of one base image: RTT and RTT minus server inference time
  stream   MANIFEST    publish-subscribe: watchdog stale actions, lock-step frames, a malformed frame,
                       a burst (newest frame wins), sequence numbers, then the stale action after
                       the frames stop
  stream-stale MANIFEST  against a server whose watchdog is shorter than one inference: each
                       frame's late action is replaced by a stale stop
"""

import argparse
import ctypes
import json
import os
import sys
import time

import numpy as np
import iceoryx2 as iox2

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from vla_ipc_types import (  # noqa: E402
    ENCODINGS,
    FRAME_MAGIC,
    MAX_IMAGE_BYTES,
    STATUS_CODE,
    VlaAction,
    VlaFrame,
    action_dict,
    fill_frame,
    layout,
)

DEADLINE = None


def log(*a):
    print("[peer]", *a, file=sys.stderr, flush=True)


def check_deadline():
    if DEADLINE is not None and time.monotonic() > DEADLINE:
        log("deadline exceeded")
        sys.exit(3)


def make_node(args):
    cfg = iox2.config.global_config()
    if args.iox_prefix:
        cfg.global_cfg.prefix = iox2.FileName.new(args.iox_prefix)
    if args.iox_root:
        cfg.global_cfg.root_path = iox2.Path.new(args.iox_root)
    return iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)


def open_retry(fn, what, timeout=10.0):
    t0 = time.monotonic()
    while True:
        try:
            return fn()
        except Exception as e:  # the server may still be creating the service
            if time.monotonic() - t0 > timeout:
                raise RuntimeError(f"opening {what} failed: {e!r}")
            time.sleep(0.05)


class Policy:
    """Request-response client of <prefix>/policy."""

    def __init__(self, node, args):
        name = iox2.ServiceName.new(f"{args.service_prefix}/policy")
        svc = open_retry(lambda: node.service_builder(name).request_response(VlaFrame, VlaAction).open(), name)
        self.client = svc.client_builder().create()
        self.poll_s = args.poll_us * 1e-6
        self.next_id = 1

    def send(self, **fields):
        rid = fields.pop("request_id", None)
        if rid is None:
            rid = self.next_id
            self.next_id += 1
        req = self.client.loan_uninit()
        fill_frame(req.payload().contents, request_id=rid, **fields)
        return rid, req.assume_init().send()

    def wait(self, pending, timeout=20.0):
        t0 = time.monotonic()
        while True:
            r = pending.receive()
            if r is not None:
                d = action_dict(r.payload().contents)
                r.delete()
                pending.delete()
                return d
            if time.monotonic() - t0 > timeout:
                pending.delete()
                return None
            if self.poll_s > 0:
                time.sleep(self.poll_s)

    def ask(self, timeout=20.0, **fields):
        rid, pending = self.send(**fields)
        return rid, self.wait(pending, timeout)


def load_manifest(path):
    with open(path) as f:
        m = json.load(f)
    for b in m["bases"]:
        raw = np.fromfile(b["file"], dtype=np.uint8)
        b["rgb"] = raw.reshape(b["height"], b["width"], 3)
        b["instruction_bytes"] = b["instruction"].encode()
    return m


def variants(base):
    """The same picture in every layout the server accepts, built with numpy."""
    rgb = base["rgb"]
    h, w, _ = rgb.shape
    alpha = np.full((h, w, 1), 255, dtype=np.uint8)
    out = [
        ("rgb8", rgb, "rgb8", 0),
        ("bgr8", rgb[..., ::-1], "bgr8", 0),
        ("rgba8", np.concatenate([rgb, alpha], axis=2), "rgba8", 0),
        ("bgra8", np.concatenate([rgb[..., ::-1], alpha], axis=2), "bgra8", 0),
    ]
    row = w * 3
    stride = row + 13
    padded = np.full((h, stride), 0xAB, dtype=np.uint8)  # garbage in the padding must be ignored
    padded[:, :row] = rgb.reshape(h, row)
    out.append(("rgb8_stride", padded, "rgb8", stride))
    out.append(("rgb8_stride_short_last_row", padded.reshape(-1)[: stride * (h - 1) + row], "rgb8", stride))
    if base.get("grey"):
        out.append(("mono8", rgb[..., 0], "mono8", 0))
    return [(n, np.ascontiguousarray(a), ENCODINGS[e], s) for n, a, e, s in out]


def exact(resp, base, rid):
    return (
        resp is not None
        and resp["status"] == 0
        and resp["request_id"] == rid
        and resp["action_dim"] == 7
        and resp["values"] == base["values"]
        and resp["tokens"] == base["tokens"]
    )


def zero_failure(resp, status_name):
    return (
        resp is not None
        and resp["status"] == STATUS_CODE[status_name]
        and resp["values"] == [0.0] * 7
        and resp["tokens"] == [0] * 7
        and resp["action_dim"] == 0
        and len(resp["message"]) > 0
    )


def mode_client(args):
    m = load_manifest(args.manifest)
    node = make_node(args)
    pol = Policy(node, args)
    failures, valid, malformed = [], [], []

    for base in m["bases"]:
        h, w = base["height"], base["width"]
        for name, arr, enc, stride in variants(base):
            check_deadline()
            rid, resp = pol.ask(width=w, height=h, encoding=enc, stride=stride, data=arr,
                                instruction=base["instruction_bytes"])
            ok = exact(resp, base, rid)
            valid.append({"case": f"{base['name']}/{name}", "ok": ok, "response": resp})
            if not ok:
                failures.append(f"{base['name']}/{name}: expected {base['values']} {base['tokens']}, got {resp}")

    b0 = m["bases"][0]
    h, w, rgb = b0["height"], b0["width"], b0["rgb"]
    good = dict(width=w, height=h, encoding=ENCODINGS["rgb8"], stride=0, data=rgb, instruction=b0["instruction_bytes"])
    n = rgb.nbytes

    def case(**over):
        d = dict(good)
        d.update(over)
        return d

    cases = [
        ("bad_encoding_99", case(encoding=99), "bad_encoding"),
        ("bad_encoding_0", case(encoding=0), "bad_encoding"),
        ("size_mismatch_short", case(data=rgb.reshape(-1)[: n - 1]), "size_mismatch"),
        ("size_mismatch_long", case(data=np.concatenate([rgb.reshape(-1), np.zeros(5, np.uint8)])), "size_mismatch"),
        ("size_mismatch_wrong_width", case(width=w + 1), "size_mismatch"),
        ("stride_shorter_than_row", case(stride=w * 3 - 1), "size_mismatch"),
        ("zero_width", case(width=0), "empty_image"),
        ("zero_height", case(height=0), "empty_image"),
        ("zero_size_no_data", case(width=0, height=0, data=b""), "empty_image"),
        ("huge_4k_rgb8", case(width=3840, height=2160, data=b""), "image_too_large"),
        ("huge_u32_dims", case(width=0xFFFFFFFF, height=0xFFFFFFFF, data=b""), "image_too_large"),
        ("huge_full_payload", case(width=1921, height=1080, encoding=ENCODINGS["rgba8"],
                                   data=np.zeros(MAX_IMAGE_BYTES, np.uint8)), "image_too_large"),
        ("empty_instruction", case(instruction=b""), "empty_instruction"),
        ("blank_instruction", case(instruction=b" \t\n "), "empty_instruction"),
        ("instruction_100kB", case(instruction=b"x" * 100_000), "instruction_too_long"),
        ("instruction_not_utf8", case(instruction=b"\xff\xfe pick"), "bad_instruction"),
        ("truncated_payload", case(data_len=MAX_IMAGE_BYTES + 1), "truncated"),
        ("truncated_payload_u32_max", case(data_len=0xFFFFFFFF), "truncated"),
        ("bad_magic", case(magic=0x12345678), "bad_magic"),
    ]
    for name, fields, want in cases:
        check_deadline()
        rid, resp = pol.ask(**fields)
        ok = zero_failure(resp, want) and resp["request_id"] == rid
        # ... and the server keeps serving: the next valid frame gets the exact action.
        rid2, resp2 = pol.ask(**good)
        after_ok = exact(resp2, b0, rid2)
        malformed.append({"case": name, "want": want, "ok": ok, "next_ok": after_ok, "response": resp})
        if not ok:
            failures.append(f"malformed {name}: wanted status {want} with zero action, got {resp}")
        if not after_ok:
            failures.append(f"after malformed {name}: the next valid request got {resp2}")
        log(f"{name}: {resp and resp['status_name']}: {resp and resp['message']}")

    out = {"valid": valid, "malformed": malformed, "failures": failures}
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"CLIENT valid={len(valid)} malformed={len(malformed)} failures={len(failures)}", flush=True)
    for x in failures:
        log("FAIL", x)
    return 0 if not failures else 1


def mode_hang(args):
    node = make_node(args)
    pol = Policy(node, args)
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, size=(1080, 1920, 4), dtype=np.uint8)
    req = pol.client.loan_uninit()
    fill_frame(req.payload().contents, request_id=999, width=1920, height=1080, encoding=ENCODINGS["rgba8"],
               stride=0, data=img, instruction=b"pick up the bowl")
    if args.send:
        pending = req.assume_init().send()
        print("SENT", flush=True)
        keep = pending  # noqa: F841  (never read: we are killed first)
    else:
        print("LOANED", flush=True)
        keep = req  # noqa: F841
    time.sleep(60)
    return 4


def mode_soak(args):
    m = load_manifest(args.manifest)
    node = make_node(args)
    pol = Policy(node, args)
    bases = m["bases"]

    def one(i, timeout):
        b = bases[i % len(bases)]
        rid, resp = pol.ask(timeout=timeout, width=b["width"], height=b["height"], encoding=ENCODINGS["rgb8"],
                            stride=0, data=b["rgb"], instruction=b["instruction_bytes"])
        return b, rid, resp

    for i in range(args.warmup):
        one(i, args.request_timeout_s)
    if args.rss_handshake:  # the test reads the server's RSS now, then says "go"
        print(f"WARM {args.warmup}", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 6
    lost, wrong, t0 = 0, 0, time.monotonic()
    seqs = []
    for i in range(args.count):
        check_deadline()
        b, rid, resp = one(i, args.request_timeout_s)
        if resp is None:
            lost += 1
            log(f"request {rid}: no response within {args.request_timeout_s} s")
            continue
        seqs.append(resp["seq"])
        if not exact(resp, b, rid):
            wrong += 1
            log(f"request {rid}: wrong response {resp}")
    dt = time.monotonic() - t0
    monotonic = all(b > a for a, b in zip(seqs, seqs[1:]))
    summary = {"count": args.count, "received": len(seqs), "lost": lost, "wrong": wrong,
               "seq_strictly_increasing": monotonic, "seconds": round(dt, 3),
               "requests_per_s": round(args.count / dt, 1)}
    print("SOAK " + json.dumps(summary), flush=True)
    if args.rss_handshake:  # stay connected while the test reads the RSS again
        sys.stdin.read()
    return 0 if lost == 0 and wrong == 0 and monotonic else 1


def pct(xs, p):
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, int(round(p / 100.0 * (len(xs) - 1)))))
    return xs[k]


def mode_bench(args):
    m = load_manifest(args.manifest)
    b = next(x for x in m["bases"] if x["name"] == args.base)
    node = make_node(args)
    pol = Policy(node, args)
    fields = dict(width=b["width"], height=b["height"], encoding=ENCODINGS["rgb8"], stride=0, data=b["rgb"],
                  instruction=b["instruction_bytes"])
    for _ in range(args.warmup):
        pol.ask(**fields)
    rtt, inf, srv = [], [], []
    for _ in range(args.count):
        check_deadline()
        t0 = time.perf_counter_ns()
        rid, resp = pol.ask(**fields)
        t1 = time.perf_counter_ns()
        if not exact(resp, b, rid):
            log("bench: wrong response", resp)
            return 1
        rtt.append(t1 - t0)
        inf.append(resp["inference_ns"])
        srv.append(resp["server_ns"])
    over = [r - i for r, i in zip(rtt, inf)]
    over_srv = [r - s for r, s in zip(rtt, srv)]
    us = lambda ns: round(ns / 1000.0, 1)  # noqa: E731
    out = {
        "client": "python", "image": f"{b['width']}x{b['height']} rgb8", "count": args.count,
        "poll_us": args.poll_us,
        "rtt_us": {"median": us(pct(rtt, 50)), "p99": us(pct(rtt, 99))},
        "inference_us": {"median": us(pct(inf, 50)), "p99": us(pct(inf, 99))},
        "overhead_us": {"median": us(pct(over, 50)), "p99": us(pct(over, 99))},
        "overhead_vs_server_total_us": {"median": us(pct(over_srv, 50)), "p99": us(pct(over_srv, 99))},
    }
    print("BENCH " + json.dumps(out), flush=True)
    return 0


class Stream:
    def __init__(self, node, args):
        fname = iox2.ServiceName.new(f"{args.service_prefix}/frames")
        aname = iox2.ServiceName.new(f"{args.service_prefix}/actions")
        fsvc = open_retry(lambda: node.service_builder(fname).publish_subscribe(VlaFrame).open(), fname)
        asvc = open_retry(lambda: node.service_builder(aname).publish_subscribe(VlaAction).open(), aname)
        self.pub = fsvc.publisher_builder().create()
        self.sub = asvc.subscriber_builder().create()
        self.poll_s = args.poll_us * 1e-6
        self.seqs = []
        self.received = []

    def publish(self, **fields):
        s = self.pub.loan_uninit()
        fill_frame(s.payload().contents, **fields)
        s.assume_init().send()

    def next_action(self, timeout):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            check_deadline()
            s = self.sub.receive()
            if s is not None:
                d = action_dict(s.payload().contents)
                s.delete()
                d["t"] = time.monotonic()
                self.seqs.append(d["seq"])
                self.received.append(d)
                return d
            if self.poll_s > 0:
                time.sleep(self.poll_s)
        return None

    def wait_for(self, pred, timeout):
        t0 = time.monotonic()
        while True:
            left = timeout - (time.monotonic() - t0)
            if left <= 0:
                return None
            d = self.next_action(left)
            if d is not None and pred(d):
                return d


def mode_stream(args):
    m = load_manifest(args.manifest)
    node = make_node(args)
    st = Stream(node, args)
    wd = args.watchdog_ms / 1000.0
    failures = []
    is_stale = lambda d: d["status"] == STATUS_CODE["stale"]  # noqa: E731

    # 1. No frames yet: the watchdog publishes stale zero actions.
    d = st.wait_for(is_stale, 3 * wd + 2)
    if not (d and zero_failure(d, "stale") and d["request_id"] == 0):
        failures.append(f"no stale zero action before the first frame: {d}")

    # 2. Lock-step frames: each gets its exact action.
    rid = 100
    for b in m["bases"]:
        for name, arr, enc, stride in variants(b)[:2]:
            rid += 1
            st.publish(request_id=rid, stamp_ns=time.time_ns(), width=b["width"], height=b["height"], encoding=enc,
                       stride=stride, data=arr, instruction=b["instruction_bytes"])
            d = st.wait_for(lambda d: d["request_id"] == rid, 20)
            if not exact(d, b, rid):
                failures.append(f"stream {b['name']}/{name}: got {d}")

    # 3. A malformed frame gets an error action with zero values; the stream keeps working.
    b0 = m["bases"][0]
    rid += 1
    st.publish(request_id=rid, width=b0["width"], height=b0["height"], encoding=77, stride=0, data=b0["rgb"],
               instruction=b0["instruction_bytes"])
    d = st.wait_for(lambda d: d["request_id"] == rid, 20)
    if not zero_failure(d, "bad_encoding"):
        failures.append(f"stream malformed frame: got {d}")

    # 4. Burst: frames faster than the server; the newest one must be answered.
    first = rid + 1
    for _ in range(5):
        rid += 1
        st.publish(request_id=rid, width=b0["width"], height=b0["height"], encoding=ENCODINGS["rgb8"], stride=0,
                   data=b0["rgb"], instruction=b0["instruction_bytes"])
    last = rid
    answered = []

    def burst_pred(d):
        if first <= d["request_id"] <= last:
            answered.append(d["request_id"])
        return d["request_id"] == last

    d = st.wait_for(burst_pred, 20)
    if not exact(d, b0, last):
        failures.append(f"burst: the newest frame {last} got {d}")

    # 5. Frames stop: a stale zero action follows within about one watchdog period.
    t_last = time.monotonic()
    d = st.wait_for(is_stale, 3 * wd + 2)
    stale_after = None if d is None else d["t"] - t_last
    if not (d and zero_failure(d, "stale")):
        failures.append(f"no stale action after the frames stopped: {d}")
    elif stale_after > 2 * wd + 0.5:
        failures.append(f"stale action came {stale_after:.3f} s after the last frame (watchdog {wd} s)")

    monotonic = all(b > a for a, b in zip(st.seqs, st.seqs[1:]))
    if not monotonic:
        failures.append(f"action sequence numbers not strictly increasing: {st.seqs}")
    summary = {"actions": len(st.received), "stale": sum(1 for x in st.received if is_stale(x)),
               "burst_answered": answered, "stale_after_s": stale_after and round(stale_after, 3),
               "seq_strictly_increasing": monotonic, "failures": failures}
    print("STREAM " + json.dumps(summary), flush=True)
    for x in failures:
        log("FAIL", x)
    return 0 if not failures else 1


def mode_stream_stale(args):
    """Server watchdog shorter than one inference: every result is discarded as stale."""
    m = load_manifest(args.manifest)
    node = make_node(args)
    st = Stream(node, args)
    failures = []
    b = m["bases"][1]
    for rid in (7, 8):
        st.publish(request_id=rid, width=b["width"], height=b["height"], encoding=ENCODINGS["rgb8"], stride=0,
                   data=b["rgb"], instruction=b["instruction_bytes"])
        d = st.wait_for(lambda d: d["request_id"] == rid, 20)
        if not (zero_failure(d, "stale") and "discarded" in d["message"]):
            failures.append(f"frame {rid}: wanted a stale stop instead of the late action, got {d}")
        else:
            log(f"frame {rid}: {d['message']} (inference {d['inference_ns'] / 1e6:.1f} ms)")
    print("STREAM_STALE " + json.dumps({"failures": failures}), flush=True)
    return 0 if not failures else 1


def main():
    global DEADLINE
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["version", "layout", "client", "hang", "soak", "bench", "stream", "stream-stale"])
    ap.add_argument("manifest", nargs="?")
    ap.add_argument("--expect", default=None)
    ap.add_argument("--service-prefix", default="vla")
    ap.add_argument("--iox-prefix", default=os.environ.get("VLA_IOX2_PREFIX"))
    ap.add_argument("--iox-root", default=os.environ.get("VLA_IOX2_ROOT"))
    ap.add_argument("--poll-us", type=float, default=20.0)
    ap.add_argument("--deadline-s", type=float, default=120.0)
    ap.add_argument("--out", default="/dev/null")
    ap.add_argument("--send", action="store_true")
    ap.add_argument("--rss-handshake", action="store_true")
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--base", default="rand224")
    ap.add_argument("--request-timeout-s", type=float, default=10.0)
    ap.add_argument("--watchdog-ms", type=float, default=300.0)
    args = ap.parse_args()
    DEADLINE = time.monotonic() + args.deadline_s
    iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)

    if args.mode == "version":
        import importlib.metadata as md

        v = md.version("iceoryx2")
        print(f"iceoryx2 {v}", flush=True)
        return 0 if args.expect in (None, v) else 5
    if args.mode == "layout":
        print(json.dumps(layout()), flush=True)
        return 0
    if not args.manifest:
        ap.error("this mode needs a MANIFEST")
    return {"client": mode_client, "hang": mode_hang, "soak": mode_soak, "bench": mode_bench,
            "stream": mode_stream, "stream-stale": mode_stream_stale}[args.mode](args)


if __name__ == "__main__":
    sys.exit(main())
