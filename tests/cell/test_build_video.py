"""`cell build --video` renders the build from a twin camera into a readable MP4."""
import cv2

from cell.cli import main


def test_build_writes_a_video(tmp_path, capsys):
    out = tmp_path / "b.mp4"
    rc = main(["build", "--twin", "--seed", "3", "--low-level", "teleport", "--designer", "scripted",
               "--ground-truth", "--video", str(out), "--out", str(tmp_path / "r.mcap"), "--png", str(tmp_path / "b.png")])
    assert rc == 0
    cap = cv2.VideoCapture(str(out))
    ok, frame = cap.read()
    assert ok and frame.shape == (360, 480, 3)
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) >= 10      # a frame per move, then the finished bridge
    assert main(["build", "--twin", "--video", str(tmp_path / "x.avi")]) == 2
