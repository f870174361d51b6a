"""A minimal viewer of the Foxglove WebSocket protocol (foxglove.sdk.v1) over a plain socket:
what the live-view test and `python -m cell.bench.live` connect to a build, in place of the
Foxglove app. It reads the server's advertisements, subscribes to topics and decodes the
message-data frames (opcode 1: subscription id u32, log time u64, payload), answering pings.
"""
from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time

SUBPROTOCOL = "foxglove.sdk.v1"       # foxglove-sdk 0.30 names the protocol so (it was foxglove.websocket.v1)


class Viewer:
    def __init__(self, host: str, port: int, timeout: float = 5.0):
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.settimeout(timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("the server closed during the handshake")
            head += chunk
        head, self._buf = head.split(b"\r\n\r\n", 1)
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"no WebSocket upgrade: {head.splitlines()[0]!r}")
        self.channels: dict = {}          # channel id -> advertisement
        self.subscriptions: dict = {}     # subscription id -> channel id
        self.server_info: dict = {}

    @classmethod
    def when_up(cls, host: str, port: int, wait: float, timeout: float = 30.0) -> "Viewer":
        """Connect once the server listens (a build opens its port after its start-up), trying
        for up to `wait` seconds."""
        end = time.monotonic() + wait
        while True:
            try:
                return cls(host, port, timeout=timeout)
            except (ConnectionError, OSError):
                if time.monotonic() > end:
                    raise
                time.sleep(0.05)

    # -- frames -------------------------------------------------------------------------------------
    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the server closed the connection")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _frame(self) -> tuple:
        payload, opcode = b"", None
        while True:
            b0, b1 = self._read(2)
            fin, op, n = b0 & 0x80, b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            data = self._read(n)
            if mask:
                data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
            if op == 9:                                  # ping: pong, and read on
                self._send(10, data)
                continue
            if op in (1, 2, 8):
                opcode = op
            payload += data
            if fin:
                return opcode, payload

    def _send(self, opcode: int, data: bytes):
        mask = os.urandom(4)
        n = len(data)
        head = bytes([0x80 | opcode]) + (bytes([0x80 | n]) if n < 126 else
                                         bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 else
                                         bytes([0x80 | 127]) + struct.pack(">Q", n))
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    # -- the protocol --------------------------------------------------------------------------------
    def next(self):
        """The next server message: ("json", dict) or ("message", (topic, log time ns, payload))."""
        op, data = self._frame()
        if op == 8:
            raise ConnectionError("the server closed the connection")
        if op == 1:
            msg = json.loads(data)
            if msg.get("op") == "advertise":
                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch
            elif msg.get("op") == "serverInfo":
                self.server_info = msg
            elif msg.get("op") == "unadvertise":
                for cid in msg.get("channelIds", []):
                    self.channels.pop(cid, None)
            return "json", msg
        if data[:1] == b"\x01":
            sub, t_ns = struct.unpack("<IQ", data[1:13])
            topic = self.channels.get(self.subscriptions.get(sub), {}).get("topic")
            return "message", (topic, t_ns, data[13:])
        return "other", data

    def wait_for_topics(self, topics, timeout: float = 5.0) -> dict:
        """{topic: advertisement} once every topic is advertised."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            have = {c["topic"]: c for c in self.channels.values()}
            if all(t in have for t in topics):
                return {t: have[t] for t in topics}
            self.next()
        raise TimeoutError(f"not advertised within {timeout} s: {sorted(set(topics) - set(have))}")

    def subscribe(self, topics) -> None:
        subs = []
        for t in topics:
            cid = next(c["id"] for c in self.channels.values() if c["topic"] == t)
            sid = len(self.subscriptions) + 1
            self.subscriptions[sid] = cid
            subs.append({"id": sid, "channelId": cid})
        self._send(1, json.dumps({"op": "subscribe", "subscriptions": subs}).encode())

    def close(self):
        try:
            self._send(8, b"")
        except OSError:
            pass
        self.sock.close()
