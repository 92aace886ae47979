"""Headless Chromium driven over the DevTools protocol, through a pipe: no websocket, no npm.

Chromium started with --remote-debugging-pipe reads commands from fd 3 and writes replies and
events to fd 4, each a JSON object ended by a NUL byte. `Browser.page()` opens a tab with
every request outside the allowed origins failed (Fetch domain) and recorded, and with its
console errors, uncaught exceptions and failed loads collected.

    with Browser.launch(tmp_path) as browser:
        page = browser.page(allowed_origin="http://127.0.0.1:8000")
        page.goto("http://127.0.0.1:8000/docs")
        page.wait_for("document.querySelectorAll('.opblock').length > 0")
"""
from __future__ import annotations

import base64
import fcntl
import json
import os
import queue
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

CHROMIUM_CANDIDATES = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-extensions", "--mute-audio", "--hide-scrollbars",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader",  # WebGL in software
         "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",  # no name resolves but loopback
         "--remote-debugging-pipe"]


def find_chromium() -> str | None:
    for name in (os.environ.get("CHROMIUM"), *CHROMIUM_CANDIDATES):
        if name and (path := shutil.which(name)):
            return path
    return None


class BrowserError(Exception):
    pass


class _Process:
    """The spawned browser: wait with a timeout, kill (the subprocess.Popen calls used here)."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode: int | None = None

    def wait(self, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        while self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
            elif time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(str(self.pid), timeout)
            else:
                time.sleep(0.05)
        return self.returncode

    def kill(self) -> None:
        try:
            os.killpg(self.pid, signal.SIGKILL)  # its own session: the renderers and helpers too
        except ProcessLookupError:
            pass


class Browser:
    def __init__(self, proc: _Process, to_browser: int, from_browser: int):
        self._proc = proc
        self._out = os.fdopen(to_browser, "wb", buffering=0)
        self._in = os.fdopen(from_browser, "rb", buffering=0)
        self._next_id = 0
        self._lock = threading.Lock()
        self._replies: dict[int, queue.Queue] = {}
        self._listeners: dict[str | None, list] = {}
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @classmethod
    def launch(cls, user_data_dir: Path, width: int = 1200, height: int = 800) -> Browser:
        exe = find_chromium()
        if exe is None:
            raise BrowserError("no chromium on PATH")
        cmd_r, cmd_w = os.pipe()  # we write commands, chromium reads them on fd 3
        ev_r, ev_w = os.pipe()  # chromium writes on fd 4, we read
        # chromium's ends moved to fds 3 and 4 by posix_spawn's file actions (a fork of this
        # threaded process runs no Python code in the child); the originals are close-on-exec
        ends = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (cmd_r, ev_w)]
        for fd in (cmd_r, ev_w):
            os.close(fd)
        args = [exe, *FLAGS, f"--user-data-dir={user_data_dir}", f"--window-size={width},{height}", "about:blank"]
        try:
            pid = os.posix_spawn(exe, args, os.environ, setsid=True, file_actions=[
                (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                (os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0),
                (os.POSIX_SPAWN_OPEN, 2, os.devnull, os.O_WRONLY, 0),
                (os.POSIX_SPAWN_DUP2, ends[0], 3),
                (os.POSIX_SPAWN_DUP2, ends[1], 4),
            ])
        finally:
            for fd in ends:
                os.close(fd)
        proc = _Process(pid)
        return cls(proc, cmd_w, ev_r)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=5)
        except (BrowserError, OSError):
            pass
        try:
            self._proc.wait(10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(10)
        self._proc.kill()  # any helper process left in its session
        for f in (self._out, self._in):
            try:
                f.close()
            except OSError:
                pass

    # ------------------------------------------------------------------ protocol
    def _read(self) -> None:
        buffer = b""
        while True:
            try:
                data = self._in.read(65536)
            except (OSError, ValueError):
                data = b""
            if not data:
                for q in list(self._replies.values()):
                    q.put({"error": {"message": "the browser closed the pipe"}})
                return
            buffer += data
            while b"\0" in buffer:
                raw, buffer = buffer.split(b"\0", 1)
                message = json.loads(raw)
                if "id" in message:
                    q = self._replies.get(message["id"])
                    if q is not None:
                        q.put(message)
                else:
                    for key in (message.get("sessionId"), None):
                        for listener in list(self._listeners.get(key, [])):
                            listener(message)

    def on(self, session: str | None, listener) -> None:
        self._listeners.setdefault(session, []).append(listener)

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 30.0) -> dict[str, Any]:
        with self._lock:
            self._next_id += 1
            call_id = self._next_id
            self._replies[call_id] = q = queue.Queue()
            message = {"id": call_id, "method": method, "params": params or {}}
            if session:
                message["sessionId"] = session
            self._out.write(json.dumps(message).encode() + b"\0")
        try:
            reply = q.get(timeout=timeout)
        except queue.Empty:
            raise BrowserError(f"{method}: no reply in {timeout} s") from None
        finally:
            self._replies.pop(call_id, None)
        if "error" in reply:
            raise BrowserError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def page(self, allowed_origin: str) -> Page:
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        return Page(self, session, allowed_origin)


class Page:
    def __init__(self, browser: Browser, session: str, allowed_origin: str):
        self.browser = browser
        self.session = session
        self.allowed_origin = allowed_origin.rstrip("/")
        self.errors: list[str] = []
        """Console errors, uncaught exceptions and failed loads, in order."""
        self.blocked: list[str] = []
        """URLs the page asked for outside the allowed origin (each was failed)."""
        self.requested: list[str] = []
        browser.on(session, self._event)
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.send(f"{domain}.enable")
        self.send("Fetch.enable", {"patterns": [{"urlPattern": "*"}]})

    def send(self, method: str, params: dict | None = None, timeout: float = 30.0) -> dict[str, Any]:
        return self.browser.send(method, params, self.session, timeout)

    def _event(self, message: dict) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Fetch.requestPaused":
            url = params["request"]["url"]
            allowed = "{0.scheme}://{0.netloc}".format(urlsplit(url)) == self.allowed_origin or url.startswith("data:")
            (self.requested if allowed else self.blocked).append(url)
            # answered without waiting for the reply: this is the thread that would read it
            if allowed:
                self._post("Fetch.continueRequest", {"requestId": params["requestId"]})
            else:
                self._post("Fetch.failRequest", {"requestId": params["requestId"], "errorReason": "BlockedByClient"})
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            self.errors.append("console: " + " ".join(str(a.get("value", a.get("description", "")))
                                                      for a in params.get("args", [])))
        elif method == "Runtime.exceptionThrown":
            d = params["exceptionDetails"]
            self.errors.append(f"exception: {d.get('exception', {}).get('description') or d.get('text')}")
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            self.errors.append(f"log: {params['entry'].get('text')} {params['entry'].get('url', '')}")
        elif method == "Network.loadingFailed" and not params.get("canceled"):
            self.errors.append(f"load failed: {params.get('errorText')}")

    def _post(self, method: str, params: dict) -> None:
        b = self.browser
        with b._lock:
            b._next_id += 1
            b._out.write(json.dumps({"id": b._next_id, "method": method, "params": params,
                                     "sessionId": self.session}).encode() + b"\0")

    # ------------------------------------------------------------------ actions
    def goto(self, url: str) -> None:
        self.send("Page.navigate", {"url": url})

    def evaluate(self, expression: str, timeout: float = 30.0) -> Any:
        result = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                                "awaitPromise": True}, timeout)
        if "exceptionDetails" in result:
            raise BrowserError(f"{expression}: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 30.0) -> Any:
        deadline = time.monotonic() + timeout
        guarded = f"(() => {{ try {{ return ({expression}); }} catch (e) {{ return false; }} }})()"
        while True:
            value = self.evaluate(guarded)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"still false after {timeout} s: {expression}; errors: {self.errors}")
            time.sleep(0.1)

    def set_viewport(self, width: int, height: int) -> None:
        """Lay the page out as in a window of width x height CSS pixels (device scale 1)."""
        self.send("Emulation.setDeviceMetricsOverride", {"width": width, "height": height, "deviceScaleFactor": 1,
                                                         "mobile": False})

    def click(self, selector: str) -> None:
        self.evaluate(f"document.querySelector({json.dumps(selector)}).click()")

    def screenshot(self, path: Path | None = None, clip_selector: str | None = None) -> bytes:
        params: dict[str, Any] = {"format": "png"}
        if clip_selector:
            r = self.evaluate(f"(() => {{ const r = document.querySelector({json.dumps(clip_selector)})"
                              ".getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; })()")
            params["clip"] = {"x": r[0], "y": r[1], "width": r[2], "height": r[3], "scale": 1}
        data = base64.b64decode(self.send("Page.captureScreenshot", params)["data"])
        if path is not None:
            Path(path).write_bytes(data)
        return data

    def pixel_stats(self, png: bytes, background: tuple[int, int, int], tolerance: int = 24) -> dict[str, Any]:
        """Decode a PNG in the page (its own decoder) and count the pixels unlike `background`:
        {"width", "height", "fraction", "mean": [r, g, b] of those pixels or None, "centroid": [x, y] of
        those pixels (in image pixels) or None}."""
        r, g, b = background
        script = f"""new Promise((resolve, reject) => {{
          const img = new Image();
          img.onload = () => {{
            const c = document.createElement('canvas');
            c.width = img.width; c.height = img.height;
            const ctx = c.getContext('2d');
            ctx.drawImage(img, 0, 0);
            const d = ctx.getImageData(0, 0, c.width, c.height).data;
            let n = 0, sr = 0, sg = 0, sb = 0, sx = 0, sy = 0;
            for (let i = 0; i < d.length; i += 4) {{
              if (Math.abs(d[i] - {r}) + Math.abs(d[i + 1] - {g}) + Math.abs(d[i + 2] - {b}) > {tolerance}) {{
                n++; sr += d[i]; sg += d[i + 1]; sb += d[i + 2];
                const p = i / 4; sx += p % c.width; sy += Math.floor(p / c.width);
              }}
            }}
            resolve({{width: c.width, height: c.height, fraction: n / (c.width * c.height),
                      mean: n ? [sr / n, sg / n, sb / n] : null, centroid: n ? [sx / n, sy / n] : null}});
          }};
          img.onerror = () => reject(new Error('not a PNG'));
          img.src = 'data:image/png;base64,{base64.b64encode(png).decode()}';
        }})"""
        return self.evaluate(script)
