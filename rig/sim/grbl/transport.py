"""The emulated GRBL's transport: the pseudo-terminal a host opens as it would
open ``/dev/ttyACM0``, the host's open (a DTR reset) and close, a USB cable
pulled and plugged back in, bytes in and out, and the thread that serves it
all in emulated time (real time divided by ``speedup``)."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import select
import struct
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from pathlib import Path

from rig.sim.grbl.machine import GrblMachine

TIOCPKT = getattr(termios, "TIOCPKT", 0x5420)
TIOCPKT_FLUSHREAD = 0x01


class GrblEmulator(GrblMachine):
    """GRBL 1.1 on a pty; ``port`` is what a host opens (see the package's
    docstring for what it emulates)."""

    def __init__(
        self,
        link: str | os.PathLike | None = None,
        *,
        speedup: float = 1.0,
        settings: dict[int, float] | None = None,
        reset_on_open: bool = True,
        boot_delay: float = 0.5,
        alarm_delay: float = 0.5,
        status_loss_every: int = 0,
        head: tuple[float, float] = (0.0, 0.0),
        limit_switches: tuple[float, float] | None = None,
    ):
        if speedup <= 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.link = Path(link) if link is not None else None
        self.speedup = speedup
        self.reset_on_open = reset_on_open
        self._lock = threading.RLock()
        self._t0 = time.monotonic()
        self._wake_r, self._wake_w = os.pipe()
        self._master: int | None = None
        self._slave_name = ""
        self._host_open = False
        self._requests: deque[Callable[[], None]] = deque()
        self._stopping = False
        self._thread: threading.Thread | None = None
        super().__init__(
            settings=settings,
            boot_delay=boot_delay,
            alarm_delay=alarm_delay,
            status_loss_every=status_loss_every,
            head=head,
            limit_switches=limit_switches,
        )
        self._open_pty()

    @property
    def port(self) -> str:
        """What a host opens: the link path if one was given, else the pty itself."""
        return str(self.link) if self.link is not None else self._slave_name

    def start(self) -> GrblEmulator:
        self._thread = threading.Thread(target=self._serve, name="grbl-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        with self._lock:
            self._stopping = True
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> GrblEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def unplug(self, power_loss: bool = True) -> None:
        """Pull the USB cable: the pty (and the link) vanish. A USB-powered Uno
        loses power with it: the motors stop where they are and GRBL forgets."""
        self._request(lambda: self._do_unplug(power_loss))

    def plug_in(self) -> None:
        """Plug the cable back: a new pty appears at the same link path."""
        self._request(self._do_plug_in)

    def head(self) -> tuple[float, float]:
        """Where the motors physically are now."""
        with self._lock:
            self._advance(self._now())
            return self._head[0], self._head[1]

    def machine_position(self) -> tuple[float, float]:
        with self._lock:
            self._advance(self._now())
            x, y, _ = self._machine_mm()
            return x, y

    def _serve(self) -> None:
        while True:
            with self._lock:
                while self._requests:
                    self._requests.popleft()()
                if self._stopping:
                    return
                now = self._now()
                self._advance(now)
                if self._booted(now):
                    self._run_main_loop(now)
                timeout = self._poll_timeout(now)
                watch = [self._wake_r] + ([self._master] if self._master is not None and self._host_open else [])
            readable, _, _ = select.select(watch, [], [], timeout)
            if self._wake_r in readable:
                os.read(self._wake_r, 4096)
            with self._lock:
                self._read_host()

    def _request(self, action: Callable[[], None]) -> None:
        done = threading.Event()

        def run() -> None:
            action()
            done.set()

        with self._lock:
            self._requests.append(run)
        self._wake()
        if self._thread is None or not self._thread.is_alive():
            with self._lock:
                self._requests.popleft()()
        elif not done.wait(timeout=5):
            raise RuntimeError("the GRBL emulator thread did not answer")

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _now(self) -> float:
        return (time.monotonic() - self._t0) * self.speedup

    def _poll_timeout(self, now: float) -> float:
        """Wall seconds until something happens inside GRBL (a block ends, a dwell
        or boot finishes), capped so a closed host is noticed when it opens."""
        cap = 0.05 if self._host_open else 0.01
        return max(0.0005, min(cap, (self._next_event(now) - now) / self.speedup))

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self._slave_name = os.ttyname(slave)
        os.close(slave)  # only the host holds the slave: its close shows as EIO on the master
        fcntl.ioctl(master, TIOCPKT, struct.pack("i", 1))
        os.set_blocking(master, False)
        self._master = master
        self._host_open = False
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
            self.link.symlink_to(self._slave_name)

    def _close_pty(self) -> None:
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        if self._master is not None:
            with contextlib.suppress(OSError):
                os.close(self._master)
        self._master, self._host_open = None, False

    def _do_unplug(self, power_loss: bool) -> None:
        self._close_pty()
        if power_loss:
            self._advance(self._now())
            self._freeze_motion()
            self._powered = False

    def _do_plug_in(self) -> None:
        self._open_pty()
        if not self._powered:
            self._powered = True
            self._power_on(self._now())

    def _read_host(self) -> None:
        """Take what the host sent. In packet mode each read is one control byte
        or 0 followed by data; EIO means no host has the port open."""
        if self._master is None:
            return
        try:
            packet = os.read(self._master, 4096)
        except BlockingIOError:
            packet = b""  # open, nothing sent
        except OSError as error:
            if error.errno != errno.EIO:
                raise
            self._host_open = False
            return
        # pyserial's open() flushes input: a FLUSHREAD packet. It also marks a reopen
        # whose close this thread did not see, so it counts as the DTR edge too.
        opened = not self._host_open or (packet[:1] not in (b"", b"\0") and packet[0] & TIOCPKT_FLUSHREAD)
        self._host_open = True
        if opened and self.reset_on_open:
            self._hardware_reset()  # DTR pulses the Uno's reset line when the port opens
        if packet[:1] == b"\0":
            self._receive(packet[1:])

    def _emit(self, text: str) -> None:
        if self._master is None or not self._host_open:
            return  # nobody listening: lost, as on a real USB serial adapter
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._master, text.encode("ascii"))
