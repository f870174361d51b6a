"""A build watched live: the recorder's channels served over the Foxglove WebSocket protocol
(foxglove-sdk's server), so the Foxglove app shows a build as it happens (docs/foxglove-layout.json:
the 3-D scene, the camera, the plan, the log).

The LiveView is one of the recorder's sinks (runtime/recorder.py): every channel the recorder
writes, with its schema, and every message on it, are the ones served; there is no second
definition. The well-known channels (/scene, /tf, the camera's, /log) and one JSON channel per
bus message kind are advertised from the start; a viewer that subscribes mid-build is sent the
latest scene and transforms at once. The server drops what a slow viewer cannot take: a viewer
that never reads, or goes, never holds the build up. Loopback only unless a host is given.
"""
from __future__ import annotations

import collections
import socket
import threading

from cell.core.errors import UsageError

DEFAULT_PORT = 8765
LATEST_TOPICS = ("/scene", "/tf")            # re-sent to a viewer that subscribes late
TF_KEEP = 32                                 # the last /tf messages: one arm tree and the camera's
STOP_WAIT_S = 2.0                            # how long closing waits for the viewers to let go


def check_port(host: str, port: int) -> None:
    """UsageError naming the port when it is out of range or already taken (before anything starts)."""
    if not 1 <= int(port) <= 65535:
        raise UsageError(f"--live {port}: a port is 1..65535")
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)      # as the server binds: a listener blocks, TIME_WAIT not
    try:
        s.bind((host, int(port)))
    except OSError as e:
        raise UsageError(f"--live {port}: port {port} on {host} is in use or cannot be bound ({e.strerror})") from None
    finally:
        s.close()


class _Handle:
    def __init__(self, view, topic, channel):
        self.view, self.topic, self.channel = view, topic, channel

    def log(self, data: bytes, t_ns: int):
        self.view._keep(self.topic, self, data, t_ns)
        self.channel.log(data, log_time=t_ns)


class LiveView:
    """LiveView(port).advertise(cell_id) -> a recorder sink; close() stops the server."""

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1", name: str = "bridge-cell"):
        import foxglove
        check_port(host, port)
        self._fg = foxglove
        self.context = foxglove.Context()
        self.handles: dict = {}                 # (topic, schema name) -> _Handle
        self._latest = {t: collections.deque(maxlen=1 if t == "/scene" else TF_KEEP) for t in LATEST_TOPICS}
        self._lock = threading.Lock()
        self._resend = threading.Event()
        self._stop = threading.Event()
        view = self

        class Listener(foxglove.ServerListener):     # the protocol's other callbacks: its defaults
            def on_subscribe(self, client, channel):
                view.on_subscribe(client, channel)
        self._listener = Listener()                 # held here: the server keeps no reference of its own
        self.server = foxglove.start_server(name=name, host=host, port=int(port), server_listener=self._listener,
                                            context=self.context)
        self.port = self.server.port
        self._thread = threading.Thread(target=self._resender, daemon=True, name="live-resend")
        self._thread.start()

    # -- the recorder's sink ------------------------------------------------------------------
    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes, encoding: str):
        with self._lock:
            h = self.handles.get((topic, schema_name))
            if h is None:
                schema = self._fg.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema_data))
                ch = self._fg.Channel(topic, schema=schema, message_encoding=encoding, context=self.context)
                h = self.handles[(topic, schema_name)] = _Handle(self, topic, ch)
            return h

    def advertise(self, cell_id: str) -> "LiveView":
        """The channels a build will use, advertised before its first message: a viewer that
        connects at the start sees them all."""
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.Log_pb2 import Log
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
        from mcap.well_known import MessageEncoding

        from cell.core.messages import KINDS, key
        from cell.runtime import recorder as R
        for topic, cls in ((R.TOPIC_SCENE, SceneUpdate), (R.TOPIC_TF, FrameTransform), (R.TOPIC_COLOUR, CompressedImage),
                           (R.TOPIC_DEPTH, CompressedImage), (R.TOPIC_CALIBRATION, CameraCalibration),
                           (R.TOPIC_LOG, Log)):
            self.channel(topic, cls.DESCRIPTOR.full_name, *R.proto_schema(cls), MessageEncoding.Protobuf)
        for cls in KINDS.values():
            self.channel(key(cell_id, cls.KEY), cls.SCHEMA, *R.Recorder._json_schema(cls), MessageEncoding.JSON)
        return self

    # -- viewers that come late ----------------------------------------------------------------
    def _keep(self, topic, handle, data, t_ns):
        q = self._latest.get(topic)
        if q is not None:
            q.append((handle, data, t_ns))

    def on_subscribe(self, client, channel) -> None:      # the server's thread: only a flag here
        if channel.topic in LATEST_TOPICS:
            self._resend.set()

    def _resender(self):
        while not self._stop.is_set():
            if not self._resend.wait(0.2):
                continue
            self._resend.clear()
            for q in self._latest.values():
                for handle, data, t_ns in list(q):
                    handle.channel.log(data, log_time=t_ns)

    def play(self, path, speed: float = 1.0, stop=None) -> int:
        """A recording's channels and messages, served at their recorded pace (x speed): `cell
        replay FILE --live`. -> messages sent. `stop`: an Event that ends it early."""
        import time

        from mcap.reader import make_reader
        sent, t0, first = 0, time.monotonic(), None
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
                if stop is not None and stop.is_set():
                    break
                h = self.channel(channel.topic, schema.name if schema else "", schema.encoding if schema else "",
                                 schema.data if schema else b"", channel.message_encoding)
                first = message.log_time if first is None else first
                wait = (message.log_time - first) / 1e9 / speed - (time.monotonic() - t0)
                if wait > 0:
                    time.sleep(wait)
                h.log(message.data, message.log_time)
                sent += 1
        return sent

    def close(self):
        if self._stop.is_set():             # closed already (its stop may still be waiting)
            return
        self._stop.set()
        self._thread.join(timeout=1.0)
        # the server's stop waits for every viewer's close handshake, which a viewer that never
        # reads never completes: the build waits STOP_WAIT_S for it, then goes on without it
        stopper = threading.Thread(target=self.server.stop, daemon=True, name="live-stop")
        stopper.start()
        stopper.join(STOP_WAIT_S)
