"""``dea-twin screenshot FILE.rrd -o OUT.png``: the blueprint of a recording, rendered by Rerun's web viewer.

It serves `FILE.rrd` with the viewer that the rerun-sdk wheel ships (``rerun
--web-viewer``, on free loopback ports), opens it in headless Chromium (software
rendering through SwiftShader, so no GPU and no display are needed), drives
Chromium through the DevTools protocol and writes a PNG once the views have drawn:
after `min_wait_s`, when two screenshots taken `poll_s` apart are the same (the
wasm viewer has started and finished drawing), or at `max_wait_s` at the latest.
The viewer opens a recording at its last time, so the PNG shows the views there.

Only the standard library is used for the DevTools protocol (a minimal websocket
client below); the programs needed are ``rerun`` (from rerun-sdk, on PATH or beside
the Python interpreter) and ``chromium`` (Debian: ``apt-get install chromium``).
Nothing listens beyond 127.0.0.1, and every process started is stopped again.
"""
from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote, urlsplit

__all__ = ["ScreenshotError", "ScreenshotResult", "find_chromium", "find_rerun", "screenshot"]

#: Chromium names tried, in order, when none is given.
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
#: Flags for headless software rendering (SwiftShader through ANGLE).
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-first-run", "--no-default-browser-check", "--mute-audio",
                  "--hide-scrollbars")


class ScreenshotError(RuntimeError):
    """The screenshot could not be taken (a program is missing, or it did not start or draw)."""


@dataclass
class ScreenshotResult:
    """What :func:`screenshot` did.

    Attributes
    ----------
    path : Path
        The PNG written.
    waited_s : float
        Seconds from opening the page to the screenshot.
    stable : bool
        Whether two consecutive screenshots agreed (False: `max_wait_s` ran out first).
    width, height : int
    """

    path: Path
    waited_s: float
    stable: bool
    width: int
    height: int


def find_chromium(executable: str | None = None) -> str:
    """The Chromium binary to use; :class:`ScreenshotError` with the way to install it if none."""
    if executable:
        exe = shutil.which(executable) or (executable if os.access(executable, os.X_OK) else None)
        if exe is None:
            raise ScreenshotError(f"`--chromium` {executable!r} is not an executable program")
        return exe
    for name in CHROMIUM_NAMES:
        exe = shutil.which(name)
        if exe:
            return exe
    raise ScreenshotError("no Chromium found (tried " + ", ".join(CHROMIUM_NAMES)
                          + "); install it (Debian/Ubuntu: `apt-get install chromium`) or give "
                            "--chromium PATH")


def find_rerun(executable: str | None = None) -> str:
    """The ``rerun`` viewer binary (PATH, then beside the interpreter)."""
    if executable:
        exe = shutil.which(executable) or (executable if os.access(executable, os.X_OK) else None)
        if exe is None:
            raise ScreenshotError(f"`--rerun` {executable!r} is not an executable program")
        return exe
    exe = shutil.which("rerun")
    if exe is None:
        beside = Path(sys.executable).with_name("rerun")
        exe = str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None
    if exe is None:
        raise ScreenshotError("no Rerun viewer binary (`rerun`) on PATH or beside the Python "
                              "interpreter; install rerun-sdk in this environment")
    return exe


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


# --- a minimal websocket client (RFC 6455), enough for the DevTools protocol ------------------
class _WebSocket:
    def __init__(self, url: str, timeout_s: float) -> None:
        u = urlsplit(url)
        self.sock = socket.create_connection((u.hostname, u.port or 80), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        path = u.path + (f"?{u.query}" if u.query else "")
        self.sock.sendall((f"GET {path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\n"
                           "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ScreenshotError("Chromium closed the DevTools connection during the handshake")
            head += chunk
        head, self._buf = head.split(b"\r\n\r\n", 1)
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ScreenshotError(f"DevTools handshake refused: {head.splitlines()[0]!r}")

    def send(self, text: str) -> None:
        data = text.encode()
        n = len(data)
        head = bytes([0x81])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        self.sock.sendall(head + mask + bytes(b ^ mask[i & 3] for i, b in enumerate(data)))

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self._buf)))
            if not chunk:
                raise ScreenshotError("Chromium closed the DevTools connection")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack(">H", self._read(2))
            elif n == 127:
                (n,) = struct.unpack(">Q", self._read(8))
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(n)
            if mask:
                payload = bytes(b ^ mask[i & 3] for i, b in enumerate(payload))
            op = b0 & 0x0F
            if op == 0x8:
                raise ScreenshotError("Chromium closed the DevTools connection")
            if op == 0x9:  # ping: answer, keep reading
                continue
            if op in (0x1, 0x0, 0x2):
                parts.append(payload)
                if b0 & 0x80:
                    return b"".join(parts).decode()

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class _DevTools:
    """Request/response over one page's DevTools websocket (events are skipped)."""

    def __init__(self, ws_url: str, timeout_s: float) -> None:
        self.ws = _WebSocket(ws_url, timeout_s)
        self.timeout_s = timeout_s
        self._id = 0

    def call(self, method: str, **params):
        self._id += 1
        mid = self._id
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == mid:
                if "error" in msg:
                    raise ScreenshotError(f"DevTools {method} failed: {msg['error'].get('message')}")
                return msg.get("result", {})
        raise ScreenshotError(f"DevTools {method} got no answer within {self.timeout_s} s")


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)  # its own session: the process and what it started
    except (ProcessLookupError, PermissionError):
        pass


def _stop(proc: subprocess.Popen | None) -> None:
    """Stop `proc` and its children (started in a session of their own: the ``rerun`` entry
    point runs the viewer binary as a child, which outlived a plain terminate)."""
    if proc is None:
        return
    _signal_group(proc, signal.SIGTERM)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        _signal_group(proc, signal.SIGKILL)
        proc.wait(5)
    _signal_group(proc, signal.SIGKILL)  # children that ignored SIGTERM after the parent left


def _wait_for(cond, timeout_s: float, what: str, proc: subprocess.Popen | None = None, log=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            tail = ""
            if log is not None:
                try:
                    tail = Path(log).read_text(errors="replace").strip().splitlines()[-1:]
                    tail = f": {tail[0]}" if tail else ""
                except OSError:
                    tail = ""
            raise ScreenshotError(f"{what}: the process exited with status {proc.returncode}{tail}")
        time.sleep(0.2)
    raise ScreenshotError(f"{what}: not ready within {timeout_s:.0f} s")


def screenshot(rrd, out, *, width: int = 1600, height: int = 1000, min_wait_s: float = 8.0,
               max_wait_s: float = 120.0, poll_s: float = 3.0, chromium: str | None = None,
               rerun: str | None = None, renderer: str = "webgl",
               report=None) -> ScreenshotResult:
    """Render the default blueprint of `rrd` in Rerun's web viewer and save a PNG.

    Parameters
    ----------
    rrd : str or Path
        The recording (``.rrd``, with its blueprint).
    out : str or Path
        The PNG to write (its folder must exist).
    width, height : int
        Viewport in CSS pixels (the PNG has this size).
    min_wait_s, max_wait_s : float
        The screenshot is taken when two in a row, `poll_s` apart, are the same, but not
        before `min_wait_s` and at the latest at `max_wait_s` (then ``stable`` is False).
    chromium, rerun : str, optional
        The programs (default: found on PATH; see :func:`find_chromium`, :func:`find_rerun`).
    renderer : str
        ``webgl`` (default; what SwiftShader renders) or ``webgpu``.
    report : callable, optional
        Called with progress lines.

    Raises
    ------
    ScreenshotError
        A program is missing, a process did not start, or the page did not load.
    """
    rrd, out = Path(rrd), Path(out)
    if not rrd.is_file():
        raise ScreenshotError(f"`FILE` {str(rrd)!r} does not exist" if not rrd.exists()
                              else f"`FILE` {str(rrd)!r} is not a file")
    try:   # the rule of every command that writes a file: create the missing folders
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ScreenshotError(f"cannot write {str(out)!r}: cannot create the folder "
                              f"{str(out.parent)!r}: {exc.strerror or exc}") from None
    if not (100 <= width <= 8000 and 100 <= height <= 8000):
        raise ScreenshotError(f"the size must be within 100..8000 pixels a side, got {width}x{height}")
    if not (0 <= min_wait_s <= max_wait_s):
        raise ScreenshotError(f"the waits must satisfy 0 <= min <= max, got {min_wait_s} and {max_wait_s}")
    chromium_exe, rerun_exe = find_chromium(chromium), find_rerun(rerun)
    say = report or (lambda m: None)
    web_port, grpc_port, dt_port = _free_port(), _free_port(), _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="dea_twin_shot_"))
    viewer = browser = None
    dev = None
    try:
        env = dict(os.environ)
        env.pop("DISPLAY", None)  # never pop up a local browser or window
        env.pop("WAYLAND_DISPLAY", None)
        env["BROWSER"] = "true"
        vlog = tmp / "rerun.log"
        with open(vlog, "wb") as fh:
            viewer = subprocess.Popen(
                [rerun_exe, "--web-viewer", "--web-viewer-port", str(web_port), "--port", str(grpc_port),
                 "--bind", "127.0.0.1", "--renderer", renderer, str(rrd.resolve())],
                stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                start_new_session=True)
        _wait_for(lambda: _listening(web_port) and _listening(grpc_port), 60.0,
                  "the Rerun web viewer did not start", viewer, vlog)
        say(f"rerun web viewer on 127.0.0.1:{web_port}, gRPC 127.0.0.1:{grpc_port}")
        blog = tmp / "chromium.log"
        with open(blog, "wb") as fh:
            browser = subprocess.Popen(
                [chromium_exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp / 'profile'}",
                 f"--remote-debugging-port={dt_port}", "--remote-debugging-address=127.0.0.1",
                 f"--window-size={width},{height}", "about:blank"],
                stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                start_new_session=True)

        def page_ws():
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{dt_port}/json/list", timeout=2) as r:
                    pages = [p for p in json.load(r) if p.get("type") == "page"]
            except (OSError, ValueError):
                return None
            return pages[0]["webSocketDebuggerUrl"] if pages else None

        ws_url = _wait_for(page_ws, 60.0, "Chromium did not start", browser, blog)
        dev = _DevTools(ws_url, timeout_s=max(60.0, 2 * poll_s))
        dev.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                 deviceScaleFactor=1, mobile=False)
        grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        url = f"http://127.0.0.1:{web_port}/?url={quote(grpc_url, safe='')}"
        t0 = time.monotonic()
        dev.call("Page.navigate", url=url)
        say(f"opened {url}")
        prev, stable, png = None, False, b""
        while True:
            time.sleep(poll_s)
            elapsed = time.monotonic() - t0
            has_canvas = dev.call("Runtime.evaluate", returnByValue=True, expression=(
                "(() => { const c = document.querySelector('canvas');"
                " return !!c && c.width > 0 && c.height > 0; })()")).get("result", {}).get("value")
            png = base64.b64decode(dev.call("Page.captureScreenshot", format="png")["data"])
            if has_canvas and elapsed >= min_wait_s and prev is not None and png == prev:
                stable = True
                break
            if elapsed >= max_wait_s:
                break
            prev = png if has_canvas else None
        waited = time.monotonic() - t0
        out.write_bytes(png)
        say(f"{'stable' if stable else 'not stable'} after {waited:.0f} s")
        return ScreenshotResult(out, waited, stable, width, height)
    finally:
        if dev is not None:
            dev.ws.close()
        _stop(browser)
        _stop(viewer)
        shutil.rmtree(tmp, ignore_errors=True)
