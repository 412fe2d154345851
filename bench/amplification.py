#!/usr/bin/env python3
"""Peak memory of a learner sent one amplifying message, from a client that knows only the
.proto (messages are written byte by byte).

For each case a fresh `boxpush learner` (push-one) is started, its VmHWM read from /proc,
one message sent, and VmHWM read again:
  episodes      a TrajectoryChunk with 5,000,000 empty EpisodeSummary entries (15 MB)
  bootstrap     a TrajectoryChunk with 5,000,000 empty Bootstrap entries (15 MB)
  capabilities  a RegisterRequest with 5,000,000 empty capabilities (10 MB)

  python3 bench/amplification.py --binary target/release/boxpush [--binary OTHER ...]

Needs grpcio (.ci/test installs it under target/test-tools/venv). Prints JSON.
"""

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time

import grpc

N = 5_000_000


def varint(v):
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def key(tag, wire):
    return varint((tag << 3) | wire)


def uint(tag, v):
    return key(tag, 0) + varint(v)


def blob(tag, data):
    return key(tag, 2) + varint(len(data)) + data


def empty_entries(tag, n):
    return (key(tag, 2) + b"\x00") * n


def register(actor):
    return uint(1, 1) + blob(2, actor.encode()) + blob(3, b"r")


def session_of(response):
    """Field 2 (session) of a RegisterResponse."""
    i = 0
    while i < len(response):
        k, i = read_varint(response, i)
        tag, wire = k >> 3, k & 7
        if wire == 0:
            _, i = read_varint(response, i)
        elif wire == 2:
            n, i = read_varint(response, i)
            if tag == 2:
                return response[i : i + n].decode()
            i += n
        else:
            raise ValueError("unexpected wire type")
    raise ValueError("no session in the RegisterResponse")


def read_varint(b, i):
    shift = v = 0
    while True:
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        if c < 0x80:
            return v, i
        shift += 7


def chunk_head(session):
    m = blob(1, session.encode()) + blob(2, b"hostile") + uint(3, 1)
    for tag, v in [(5, 1), (6, 1), (7, 1), (8, 25), (9, 18), (10, 2), (11, 1)]:
        m += uint(tag, v)
    return m


def hwm_kb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return 0


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def one(binary, case):
    port = free_port()
    log = tempfile.TemporaryFile()
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    p = subprocess.Popen(
        [binary, "learner", "--listen", f"127.0.0.1:{port}", "--scenario", "push-one", "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=log,
        env=env,
    )
    try:
        ch = grpc.insecure_channel(
            f"127.0.0.1:{port}",
            options=[("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)],
        )
        grpc.channel_ready_future(ch).result(timeout=30)
        reg = ch.unary_unary("/boxpush.v1.Learner/Register")
        push = ch.stream_stream("/boxpush.v1.Learner/PushTrajectories")
        session = session_of(reg(register("probe"), timeout=30))
        time.sleep(0.5)
        before = hwm_kb(p.pid)
        if case == "capabilities":
            msg = register("caps") + empty_entries(4, N)
            call = lambda: reg(msg, timeout=60)
        else:
            tag = 23 if case == "episodes" else 20
            msg = chunk_head(session) + empty_entries(tag, N)
            call = lambda: next(iter(push(iter([msg]), timeout=60)))
        try:
            call()
            code = "OK"
        except grpc.RpcError as e:
            code = e.code().name
        time.sleep(0.5)
        after = hwm_kb(p.pid)
        return {
            "wire_bytes": len(msg),
            "hwm_before_kb": before,
            "hwm_after_kb": after,
            "growth_per_wire_byte": round((after - before) * 1024 / len(msg), 2),
            "status": code,
            "learner_alive": p.poll() is None,
        }
    finally:
        p.kill()
        p.wait()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", action="append", required=True)
    a = ap.parse_args()
    out = {}
    for b in a.binary:
        out[b] = {case: one(b, case) for case in ["episodes", "bootstrap", "capabilities"]}
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
