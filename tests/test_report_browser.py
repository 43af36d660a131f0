"""The reports opened by a real browser: headless Chromium loads ``index.html`` of ``jaxcal
calibrate`` on the bundled corners (and of ``jaxcal handeye --report`` on the KUKA set) with
no console error, no failed request and every ``<img>`` decoded (``naturalWidth > 0``); a
screenshot of the page and one of each panel are saved under the test's tmp dir.

Chromium is driven through its DevTools protocol (CDP, https://chromedevtools.github.io/
devtools-protocol/) over a websocket (RFC 6455), with the small client below (standard library
only). Skipped, with the reason, when no Chromium is installed (Debian: ``apt-get install
chromium``).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import time
from pathlib import Path

import pytest
from conftest import BUNDLED_DATA, shared_set

pytest.importorskip("matplotlib")

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
START_TIMEOUT_S = 60.0
LOAD_TIMEOUT_S = 60.0
VIEW_WIDTH = 1300


def _browser() -> str:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    pytest.skip(f"no Chromium found on PATH (tried {', '.join(BROWSERS)}); "
                "install it, e.g. apt-get install chromium")


class _WebSocket:
    """A minimal websocket client (RFC 6455): text frames, masked, no extensions."""

    def __init__(self, port: int, path: str):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=LOAD_TIMEOUT_S)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                           "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n")
                          .encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("websocket handshake: connection closed")
            head += chunk
        status, _, self.buffer = head.partition(b"\r\n\r\n")
        if b" 101 " not in status.split(b"\r\n")[0]:
            raise ConnectionError(f"websocket handshake refused: {status[:200]!r}")

    def _read(self, n: int) -> bytes:
        while len(self.buffer) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("websocket closed")
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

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
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)
            opcode = b0 & 0x0F
            if opcode == 0x8:
                raise ConnectionError("websocket closed by the browser")
            if opcode in (0x9, 0xA):  # ping / pong: not used by Chromium's DevTools
                continue
            parts.append(payload)
            if b0 & 0x80:
                return b"".join(parts).decode()


class Browser:
    """Headless Chromium with one page, driven over CDP (flattened target sessions)."""

    def __init__(self, exe: str, profile: Path):
        profile.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
             "--no-default-browser-check", "--disable-extensions", "--mute-audio",
             "--allow-file-access-from-files", f"--user-data-dir={profile}",
             "--remote-debugging-port=0", f"--window-size={VIEW_WIDTH},900", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (port_file.is_file() and len(port_file.read_text().split()) >= 2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError("Chromium did not start its DevTools endpoint")
            time.sleep(0.1)
        port, path = port_file.read_text().split()[:2]
        self.ws = _WebSocket(int(port), path)
        self.next_id = 0
        self.events: list[dict] = []
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget",
                                 {"targetId": target, "flatten": True})["sessionId"]

    def call(self, method: str, params: dict | None = None, session: bool = False) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        self.ws.send(json.dumps(msg))
        while True:
            reply = json.loads(self.ws.recv())
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def page(self, method: str, params: dict | None = None) -> dict:
        return self.call(method, params, session=True)

    def wait_for(self, method: str, timeout: float = LOAD_TIMEOUT_S) -> dict:
        for i, e in enumerate(self.events):
            if e.get("method") == method:
                return self.events.pop(i)
        self.ws.sock.settimeout(timeout)
        while True:
            e = json.loads(self.ws.recv())
            if e.get("method") == method:
                return e
            self.events.append(e)

    def close(self) -> None:
        if getattr(self, "ws", None) is not None:
            self.ws.sock.close()
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _problems(events: list[dict]) -> list[str]:
    """Console errors, uncaught exceptions, error log entries and failed requests."""
    out = []
    for e in events:
        m, p = e.get("method"), e.get("params", {})
        if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            out.append("console: " + " ".join(str(a.get("value", a.get("description")))
                                               for a in p.get("args", [])))
        elif m == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            out.append(f"exception: {d.get('exception', {}).get('description', d.get('text'))}"
                       f" at {d.get('url', '')}:{d.get('lineNumber')}")
        elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            out.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        elif m == "Network.loadingFailed":
            out.append(f"request failed: {p.get('errorText')}")
    return out


def open_and_check(index: Path, shots: Path) -> dict:
    """Open ``index`` in headless Chromium; return the images' state, the problems found and
    the screenshots written to ``shots`` (``page.png``, ``panel_<id>.png``)."""
    browser = Browser(_browser(), shots.parent / f"{shots.name}_profile")
    try:
        for domain in ("Page", "Runtime", "Log", "Network"):
            browser.page(f"{domain}.enable")
        browser.page("Emulation.setDeviceMetricsOverride",
                     {"width": VIEW_WIDTH, "height": 900, "deviceScaleFactor": 1,
                      "mobile": False})
        browser.page("Page.navigate", {"url": index.resolve().as_uri()})
        browser.wait_for("Page.loadEventFired")
        state = browser.page("Runtime.evaluate", {"returnByValue": True, "expression": """
            JSON.stringify({
              images: [...document.images].map(i => ({src: i.src.slice(0, 40),
                complete: i.complete, naturalWidth: i.naturalWidth, alt: i.alt})),
              sections: [...document.querySelectorAll('section')].map(s => {
                const r = s.getBoundingClientRect();
                return {id: s.id, x: r.left + scrollX, y: r.top + scrollY,
                        width: r.width, height: r.height};
              }),
              height: document.documentElement.scrollHeight,
              title: document.title})"""})["result"]["value"]
        state = json.loads(state)
        shots.mkdir(parents=True, exist_ok=True)
        written = []
        clips = [("page", {"x": 0, "y": 0, "width": VIEW_WIDTH, "height": state["height"]})]
        clips += [(f"panel_{s['id']}", {k: s[k] for k in ("x", "y", "width", "height")})
                  for s in state["sections"]]
        for name, clip in clips:
            png = browser.page("Page.captureScreenshot", {
                "format": "png", "captureBeyondViewport": True, "clip": {**clip, "scale": 1}})
            path = shots / f"{name}.png"
            path.write_bytes(base64.b64decode(png["data"]))
            written.append(path)
        time.sleep(0.2)  # let late console messages arrive
        browser.call("Browser.getVersion")  # drains the events queued meanwhile
        state["problems"] = _problems(browser.events)
        state["screenshots"] = written
        return state
    finally:
        browser.close()


def _assert_page(state: dict, n_images: int) -> None:
    assert state["problems"] == []
    assert len(state["images"]) == n_images
    for img in state["images"]:
        assert img["complete"] and img["naturalWidth"] > 0, img
        assert img["src"].startswith("data:image/png;base64,"), img  # self-contained page
    for path in state["screenshots"]:
        assert path.stat().st_size > 1000
    assert state["height"] > 900


def test_the_check_sees_a_broken_page(tmp_path):
    """The checks are not vacuous: a missing image, a console error and an exception are seen."""
    _browser()
    page = tmp_path / "broken.html"
    page.write_text("<!DOCTYPE html><html><head><link rel='icon' href='data:,'></head><body>"
                    "<img src='missing.png'><script>console.error('kaput');"
                    "undefinedFunction();</script></body></html>")
    state = open_and_check(page, tmp_path / "shots")
    assert [i["naturalWidth"] for i in state["images"]] == [0]
    text = "\n".join(state["problems"])
    assert "kaput" in text and "undefinedFunction" in text and "request failed" in text


def test_calibration_report_in_chromium(tmp_path):
    from jaxcal import cli

    _browser()
    out = tmp_path / "out"
    assert cli.main(["calibrate", str(BUNDLED_DATA / "opencv_left_chessboard" / "corners.json"),
                     "--out", str(out)]) == 0
    index = out / "report" / "index.html"
    state = open_and_check(index, tmp_path / "shots")
    pngs = sorted(p.stem for p in (out / "report").glob("*.png"))
    _assert_page(state, len(pngs))
    assert sorted(s["id"] for s in state["sections"]) == pngs
    assert state["title"] == "jaxcal calibration report"
    # the page still shows everything when moved away from its PNGs
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(index, alone / "index.html")
    moved = open_and_check(alone / "index.html", tmp_path / "shots_alone")
    _assert_page(moved, len(pngs))


def test_handeye_report_in_chromium(tmp_path):
    import argparse

    from jaxcal.cli.handeye import REPORT_DIR, add_handeye_arguments, main_handeye

    _browser()
    d = shared_set("handeye_kuka_1")
    args = add_handeye_arguments(argparse.ArgumentParser()).parse_args(
        ["--robot", str(d / "robot_poses_T_base_gripper.csv"),
         "--camera", str(d / "camera_poses_T_cam_target_opencv.csv"), "--method", "park",
         "--out", str(tmp_path / "he"), "--report"])
    assert main_handeye(args) == 0
    state = open_and_check(tmp_path / "he" / REPORT_DIR / "index.html", tmp_path / "shots")
    _assert_page(state, 3)
    assert [s["id"] for s in state["sections"]] == [
        "handeye_residuals", "handeye_consistency", "handeye_motion"]
