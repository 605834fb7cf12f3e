"""Camera backends: OpenCV on real video files (cv2.VideoWriter), image
sequences, and a live MJPEG-over-HTTP stream served here; the Spinnaker backend
only for its import guard (no PySpin, no FLIR camera on this machine)."""

from __future__ import annotations

import http.server
import importlib.util
import socketserver
import threading
import time

import cv2
import numpy as np
import pytest

from rig.cameras import CameraError
from rig.cameras.opencv import OpenCVCamera
from rig.clock import SimClock, WallClock
from validation.problems import BadInput

pytestmark = pytest.mark.timeout(60)

BITS = 8


def numbered_frame(index: int, width: int = 160, height: int = 120) -> np.ndarray:
    """A frame that carries its index in 8 black/white blocks: survives JPEG and MPEG-4."""
    frame = np.full((height, width, 3), 90, np.uint8)
    block = width // BITS
    for bit in range(BITS):
        if index >> bit & 1:
            frame[: height // 2, bit * block : (bit + 1) * block] = 255
        else:
            frame[: height // 2, bit * block : (bit + 1) * block] = 0
    return frame


def frame_number(frame: np.ndarray) -> int:
    height, width = frame.shape[:2]
    block = width // BITS
    top = frame[: height // 2].mean(axis=2)
    return sum(1 << bit for bit in range(BITS) if top[:, bit * block + 2 : (bit + 1) * block - 2].mean() > 127)


def write_video(path, frames: int, fps: float, fourcc: str = "MJPG") -> str:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (160, 120))
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} here"
    for index in range(frames):
        writer.write(numbered_frame(index))
    writer.release()
    return str(path)


def write_sequence(folder, frames: int) -> str:
    folder.mkdir(exist_ok=True)
    for index in range(frames):
        cv2.imwrite(str(folder / f"img_{index:03d}.png"), numbered_frame(index, 80, 64))
    return str(folder / "img_%03d.png")


# -- recordings played on the rig's clock -------------------------------------------------------------


@pytest.mark.parametrize("fourcc, suffix", [("MJPG", ".avi"), ("mp4v", ".mp4")])
def test_a_video_file_plays_on_the_clock_and_drops_stale_frames(tmp_path, fourcc, suffix):
    clock = SimClock()
    camera = OpenCVCamera(write_video(tmp_path / f"clip{suffix}", 40, fps=10, fourcc=fourcc), clock=clock)
    assert camera.resolution == (160, 120) and camera.fps == pytest.approx(10)
    assert frame_number(camera.grab()) == 0 and clock.now() == pytest.approx(0.1)  # exposed 0..0.1 s
    clock.sleep(0.55)  # the rig does something else: frames 1-5 are exposed meanwhile
    assert frame_number(camera.grab()) == 5  # the newest complete one; 1-4 are stale
    frame = camera.grab(not_before=2.0)  # the motors stopped at t = 2 s
    assert frame_number(frame) == 20 and clock.now() == pytest.approx(2.1)
    assert frame_number(camera.grab(not_before=1.0)) == 21  # never an older frame, never one twice
    assert frame.dtype == np.uint8 and frame.shape == (120, 160, 3)
    camera.close()


def test_a_recording_loops_or_ends_with_a_clear_error(tmp_path):
    path = write_video(tmp_path / "short.avi", 12, fps=10)
    looping = OpenCVCamera(path, clock=SimClock())
    assert frame_number(looping.grab(not_before=1.5)) == 3  # playback frame 15 is the file's frame 3
    ending = OpenCVCamera(path, clock=SimClock(), loop=False)
    with pytest.raises(CameraError, match="ended after 12 frames"):
        ending.grab(not_before=1.5)


def test_an_image_sequence_plays_at_the_given_rate_and_size(tmp_path):
    clock = SimClock()
    camera = OpenCVCamera(write_sequence(tmp_path / "seq", 6), fps=2, width=40, height=32, clock=clock)
    assert camera.resolution == (40, 32)
    frames = [camera.grab() for _ in range(3)]
    assert [frame.shape for frame in frames] == [(32, 40, 3)] * 3
    assert clock.now() == pytest.approx(1.5)  # three frames at 2 fps
    full = OpenCVCamera(str(tmp_path / "seq" / "img_%03d.png"), fps=2, clock=SimClock())
    assert [frame_number(full.grab()) for _ in range(3)] == [0, 1, 2]


def test_a_source_that_stops_delivering_fails_after_bounded_retries_then_reconnects(tmp_path):
    pattern = write_sequence(tmp_path / "seq", 5)
    camera = OpenCVCamera(pattern, fps=10, clock=SimClock(), retries=2, retry_wait=0.5)
    assert [frame_number(camera.grab()) for _ in range(2)] == [0, 1]
    for image in (tmp_path / "seq").iterdir():
        image.unlink()  # the camera goes away
    with pytest.raises(CameraError, match=r"no frame in 3 attempts.*first file of the sequence\) exists"):
        for _ in range(5):
            camera.grab()  # FFmpeg's image2 reader has read a few files ahead
    write_sequence(tmp_path / "seq", 5)  # and comes back
    assert frame_number(camera.grab()) == 0  # reopened: a recording starts again


def test_bad_camera_sources_are_bad_input(tmp_path):
    with pytest.raises(BadInput, match="no such video file"):
        OpenCVCamera(str(tmp_path / "missing.avi"))
    (tmp_path / "notes.txt").write_text("not a video")
    with pytest.raises(BadInput, match="OpenCV cannot open this source"):
        OpenCVCamera(str(tmp_path / "notes.txt"))
    with pytest.raises(BadInput, match="video devices"):
        OpenCVCamera(57)  # no such /dev/video57
    with pytest.raises(BadInput, match="give both width and height"):
        OpenCVCamera(write_video(tmp_path / "v.avi", 2, 10), width=640)
    with pytest.raises(BadInput, match="wall clock"):
        OpenCVCamera("http://127.0.0.1:9/stream.mjpg", clock=SimClock())


# -- a live stream ---------------------------------------------------------------------------------


class MjpegServer:
    """A live camera on HTTP (multipart MJPEG, as IP cameras serve it): numbered
    frames at ``fps``, remembering when each was sent (its "exposure")."""

    def __init__(self, fps: float = 25.0, port: int = 0):
        self.fps = fps
        self.sent_at: dict[int, float] = {}
        self.next_index = 0
        self.stopped = threading.Event()
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_GET(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                server.stream(self.wfile)

        socketserver.ThreadingTCPServer.allow_reuse_address = True
        self.http = socketserver.ThreadingTCPServer(("127.0.0.1", port), Handler)
        self.http.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.http.server_address[1]}/stream.mjpg"
        threading.Thread(target=self.http.serve_forever, daemon=True).start()

    def stream(self, out) -> None:
        start, sent = time.monotonic(), 0
        try:
            while not self.stopped.is_set():
                index, self.next_index = self.next_index % 256, self.next_index + 1
                jpeg = cv2.imencode(".jpg", numbered_frame(index))[1].tobytes()
                self.sent_at[index] = time.monotonic()
                out.write(
                    b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg) + jpeg + b"\r\n"
                )
                sent += 1
                time.sleep(max(0.0, start + sent / self.fps - time.monotonic()))
        except (BrokenPipeError, ConnectionResetError):
            pass

    def stop(self) -> None:
        self.stopped.set()
        self.http.shutdown()
        self.http.server_close()


@pytest.fixture
def live():
    server = MjpegServer()
    yield server
    server.stop()


def test_after_a_move_a_live_camera_never_returns_a_frame_from_before(live):
    clock = WallClock()
    camera = OpenCVCamera(live.url, fps=live.fps, clock=clock)
    camera.grab()
    time.sleep(0.6)  # the head moves; the stream keeps sending and the socket buffers ~15 frames
    stale = camera.grab()  # no freshness asked: what the buffer holds
    assert live.sent_at[frame_number(stale)] < clock.now() - 0.3
    time.sleep(0.6)
    stopped = clock.now()
    fresh = camera.grab(not_before=stopped)
    assert live.sent_at[frame_number(fresh)] >= stopped
    assert clock.now() - stopped < 0.5  # the buffer is drained, not waited out
    camera.close()


def test_a_live_stream_that_goes_away_fails_clearly_and_reconnects(live):
    camera = OpenCVCamera(live.url, fps=live.fps, retries=2, retry_wait=0.05)
    camera.grab()
    port = live.http.server_address[1]
    live.stop()
    with pytest.raises(CameraError, match="no frame in 3 attempts.*Check the URL"):
        for _ in range(100):
            camera.grab()  # what the socket still holds comes first
    again = MjpegServer(port=port)
    try:
        frame = camera.grab(not_before=time.monotonic())
        assert frame.shape == (120, 160, 3)
    finally:
        again.stop()
        camera.close()


# -- FLIR Spinnaker ----------------------------------------------------------------------------------


def test_spinnaker_backend_imports_without_pyspin_and_says_how_to_install():
    import rig.cameras.spinnaker as spinnaker  # must import with no PySpin anywhere

    if importlib.util.find_spec("PySpin") is not None:
        pytest.skip("PySpin is installed here: the import guard cannot be exercised")
    with pytest.raises(BadInput, match="Spinnaker SDK") as caught:
        spinnaker.SpinnakerCamera()
    problem = caught.value.problems[0]
    assert problem.key == "backend" and "spinnaker_python" in problem.message
    assert "pip install pyspin" in problem.message  # warned off the unrelated PyPI package
