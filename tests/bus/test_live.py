"""`cell build --live`: a viewer speaking the Foxglove WebSocket protocol connects to a build as
it runs, sees the channels advertised with their schema names, subscribes, and decodes a
foxglove.SceneUpdate and a foxglove.FrameTransform from the build. A port in use is exit 2."""
import socket
import threading
import time

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from cell.bench.live_viewer import Viewer
from cell.cli import main
from cell.core.scene import make_scene
from cell.runtime.build import BuildOptions, run_build


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_viewer_decodes_the_scene_and_the_transforms_of_a_running_build(tmp_path):
    port, result = _free_port(), {}
    opts = BuildOptions(policy="", designer="scripted", scan="ground_truth", low_level="motion", live=port,
                        out=str(tmp_path / "live.mcap"), display=None)
    build = threading.Thread(target=lambda: result.update(r=run_build(make_scene([0.25] * 3, gap=0.15), opts)))
    build.start()
    try:
        v = Viewer.when_up("127.0.0.1", port, wait=90)   # the build opens the port once its start-up is done
        ads = v.wait_for_topics(["/scene", "/tf", "/log", "cell/cell0/trajectory", "cell/cell0/instruction"],
                                timeout=30)
        assert ads["/scene"]["schemaName"] == "foxglove.SceneUpdate" and ads["/scene"]["encoding"] == "protobuf"
        assert ads["/tf"]["schemaName"] == "foxglove.FrameTransform"
        assert ads["cell/cell0/trajectory"]["encoding"] == "json"
        v.subscribe(["/scene", "/tf"])
        scene = tf = None
        end = time.monotonic() + 60
        while (scene is None or tf is None) and time.monotonic() < end:
            kind, m = v.next()
            if kind != "message":
                continue
            topic, _, payload = m
            if topic == "/scene" and scene is None:
                scene = SceneUpdate.FromString(payload)
            elif topic == "/tf" and tf is None:
                tf = FrameTransform.FromString(payload)
        v.close()
    finally:
        build.join(timeout=120)
    assert scene is not None and scene.entities and any(e.cubes for e in scene.entities)
    assert tf is not None and tf.parent_frame_id and tf.child_frame_id
    assert result["r"].report.fault is None and result["r"].verified


def test_live_on_a_port_in_use_is_exit_2_naming_it(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["build", "--twin", "--ground-truth", "--live", str(port), "--seed", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"port {port}" in err[0]


def test_a_recording_replayed_live_serves_its_channels(tmp_path):
    """`cell replay FILE --live`: the recording's channels with their schemas, and its scene."""
    from cell.core.messages import LogMsg, SceneMsg
    from cell.runtime.live import LiveView
    from cell.runtime.recorder import Recorder
    path = tmp_path / "r.mcap"
    with Recorder(None, path) as rec:
        rec.write(SceneMsg.of(make_scene([0.2, 0.3], gap=0.3), stage="scan", source="twin"))
        for k in range(5):
            rec.write(LogMsg(level="info", text=f"line {k}", source="test"), t_ns=time.time_ns() + k * 100_000_000)
    view = LiveView(_free_port())
    try:
        v = Viewer("127.0.0.1", view.port, timeout=30)
        play = threading.Thread(target=view.play, args=(path, 1.0))
        play.start()
        ads = v.wait_for_topics(["/scene", "cell/cell0/scene"], timeout=30)
        assert ads["/scene"]["schemaName"] == "foxglove.SceneUpdate" and ads["cell/cell0/scene"]["encoding"] == "json"
        v.subscribe(["/scene"])
        end, scene = time.monotonic() + 30, None
        while scene is None and time.monotonic() < end:
            kind, m = v.next()
            if kind == "message" and m[0] == "/scene":
                scene = SceneUpdate.FromString(m[2])
        play.join(timeout=30)
        v.close()
    finally:
        view.close()
    assert scene is not None and len([e for e in scene.entities if e.cubes]) >= 4      # 2 cliffs, 2 blocks


def test_a_viewer_that_subscribes_and_never_reads_holds_nothing_up():
    """A viewer subscribed to the camera that never reads its socket: 3,000 images of 300 kB
    (its TCP buffers fill after a few) are all handed to the server (it drops what the viewer
    cannot take instead of waiting), a second viewer that reads still gets messages, and the
    build's end (closing the live view) does not wait for the stalled viewer to let go."""
    import socket
    import threading

    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.well_known import MessageEncoding

    from cell.bench.live_viewer import Viewer
    from cell.runtime import recorder as R
    from cell.runtime.live import LiveView
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    view = LiveView(port)
    stalled = reader = None
    try:
        h = view.channel(R.TOPIC_COLOUR, CompressedImage.DESCRIPTOR.full_name, *R.proto_schema(CompressedImage),
                         MessageEncoding.Protobuf)
        stalled = Viewer.when_up("127.0.0.1", port, wait=30)
        stalled.wait_for_topics([R.TOPIC_COLOUR], timeout=10)
        stalled.subscribe([R.TOPIC_COLOUR])
        sent = []
        logger = threading.Thread(target=lambda: sent.extend(h.log(bytes(300_000), k) or 1 for k in range(3000)),
                                  daemon=True)
        logger.start()
        logger.join(timeout=120)
        assert not logger.is_alive() and len(sent) == 3000       # never blocked on the stalled viewer
        reader = Viewer.when_up("127.0.0.1", port, wait=30)
        reader.wait_for_topics([R.TOPIC_COLOUR], timeout=10)
        reader.subscribe([R.TOPIC_COLOUR])
        stop = threading.Event()
        ticker = threading.Thread(target=lambda: [h.log(b"after", 1) for _ in iter(lambda: stop.wait(0.05), True)],
                                  daemon=True)
        ticker.start()                  # until the reader's subscription is in, messages go nowhere
        try:
            kinds = [reader.next()[0] for _ in range(20)]
        finally:
            stop.set()
        assert "message" in kinds
        closer = threading.Thread(target=view.close, daemon=True)
        closer.start()                  # the stalled viewer still connected, and still not reading
        closer.join(timeout=60)
        assert not closer.is_alive()    # the server's stop alone would wait for it for ever
    finally:
        for v in (stalled, reader):
            if v is not None:
                v.close()
        view.close()
