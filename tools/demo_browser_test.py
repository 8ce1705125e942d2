#!/usr/bin/env python3
"""Drives the demo page at / in a real browser (Debian's chromium, headless) against a running
`surgwam serve`, over the DevTools protocol (Python standard library only), and checks the DOM and a
screenshot:

  1. load the page, press "Load the bundled example";
  2. click a frame with real mouse events and check that its point moved;
  3. put the point back (the example's) and press "Forecast";
  4. check the result: the last frame and a playing predicted frame, the timings, the model identity;
  5. save a screenshot (--screenshot) and check that it is a real, non-blank PNG;
  6. move a point out of its frame, press "Forecast", and check that the error is shown in words.

    python3 tools/demo_browser_test.py --url http://127.0.0.1:8080 --screenshot docs/demo.png

Exits nonzero, saying which step failed.
"""

import argparse
import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
import zlib

sys.path.insert(0, os.path.dirname(__file__))
from live_timing import WebSocket  # noqa: E402  (the same minimal WebSocket client)


def fail(step, why):
    raise SystemExit(f"demo_browser_test: FAIL at {step}: {why}")


class DevTools:
    def __init__(self, ws):
        self.ws, self.next_id = ws, 0

    def call(self, method, **params):
        self.next_id += 1
        self.ws.send_text(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv_text())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def eval(self, expression):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, step, expression, seconds=60.0):
        deadline = time.time() + seconds
        while time.time() < deadline:
            if self.eval(expression):
                return
            time.sleep(0.1)
        shown = self.eval("document.getElementById('error').textContent")
        fail(step, f"timed out waiting for {expression}; error shown: {shown!r}")


def png_is_not_blank(png):
    """Decodes an 8-bit RGB/RGBA PNG (what chromium writes) and says whether it has many colours."""
    if png[:8] != b"\x89PNG\r\n\x1a\n":
        return False, "not a PNG"
    pos, idat, width, height, ctype = 8, b"", 0, 0, 0
    while pos < len(png):
        (n,) = struct.unpack("!I", png[pos : pos + 4])
        kind, data = png[pos + 4 : pos + 8], png[pos + 8 : pos + 8 + n]
        if kind == b"IHDR":
            width, height, depth, ctype = struct.unpack("!IIBB", data[:10])
        elif kind == b"IDAT":
            idat += data
        pos += 12 + n
    raw = zlib.decompress(idat)
    bpp = 4 if ctype == 6 else 3
    stride = width * bpp + 1
    # Sample unfiltered bytes of a few rows: a blank page would show one colour.
    colours = set()
    for y in range(0, height, max(1, height // 40)):
        row = raw[y * stride + 1 : (y + 1) * stride]
        colours.update(row[i : i + 3] for i in range(0, len(row) - 3, bpp * 7))
    return len(colours) > 50, f"{width}x{height}, {len(colours)} distinct sampled values"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8080")
    p.add_argument("--screenshot", default=None, help="where to save the screenshot (PNG)")
    p.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser") or "chromium")
    a = p.parse_args()

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    profile = tempfile.mkdtemp(prefix="surgwam-chromium-")
    browser = subprocess.Popen(
        [
            a.chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
            "--no-first-run", f"--user-data-dir={profile}", f"--remote-debugging-port={port}",
            "--window-size=1280,1100", "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        target = None
        for _ in range(150):
            try:
                pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json"))
                target = next((t for t in pages if t.get("type") == "page"), None)
                if target:
                    break
            except OSError:
                pass
            time.sleep(0.2)
        if not target:
            fail("start", "chromium's DevTools endpoint did not come up")
        path = target["webSocketDebuggerUrl"].split(f":{port}", 1)[1]
        dt = DevTools(WebSocket("127.0.0.1", port, path))
        dt.call("Page.enable")
        dt.call("Runtime.enable")

        dt.call("Page.navigate", url=a.url.rstrip("/") + "/")
        dt.wait_for("load the page", "document.readyState === 'complete' && !!document.getElementById('load-example')")
        dt.eval("document.getElementById('load-example').click()")
        dt.wait_for("load the example", "document.querySelectorAll('#history canvas').length === 5")
        dt.wait_for("example points", "!document.getElementById('forecast').disabled")

        # A real click on the first frame moves its point.
        before = dt.eval("JSON.stringify(state.points[0])")
        box = dt.eval(
            "(() => { const r = document.querySelector('#history canvas').getBoundingClientRect();"
            " return [r.left, r.top, r.width, r.height]; })()"
        )
        x, y = box[0] + box[2] * 0.25, box[1] + box[3] * 0.75
        for kind in ("mousePressed", "mouseReleased"):
            dt.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)
        after = dt.eval("JSON.stringify(state.points[0])")
        if before == after:
            fail("click a point", f"the first frame's point stayed at {before}")
        dt.eval(f"state.points[0] = {before}; drawHistory(); ready();")

        dt.eval("document.getElementById('forecast').click()")
        dt.wait_for("forecast", "document.body.dataset.forecast === 'done'", seconds=120)
        checks = {
            "result shown": "!document.getElementById('result').hidden",
            "no error": "document.getElementById('error').textContent === ''",
            "a predicted frame is playing": "+document.getElementById('player').dataset.step >= 1",
            "15 predicted frames": "/of 15$/.test(document.getElementById('player-caption').textContent)",
            "timings": "document.querySelectorAll('#timings tr').length >= 6",
            "identity": "/tiny/.test(document.getElementById('identity').textContent)",
            "last frame drawn": "document.getElementById('last-frame').width > 0",
        }
        for name, expr in checks.items():
            if not dt.eval(expr):
                fail(name, expr)
        shot = base64.b64decode(dt.call("Page.captureScreenshot", format="png")["data"])
        ok, why = png_is_not_blank(shot)
        if not ok:
            fail("screenshot", why)
        if a.screenshot:
            with open(a.screenshot, "wb") as f:
                f.write(shot)

        # An error is shown in words.
        dt.eval("document.body.dataset.forecast = ''; state.points[0] = [99999, 1]; ready();")
        dt.eval("document.getElementById('forecast').click()")
        dt.wait_for("error shown", "document.getElementById('error').textContent.length > 0")
        error = dt.eval("document.getElementById('error').textContent")
        if "outside" not in error:
            fail("error in words", error)
        print(f"demo_browser_test: ok (screenshot {why}; error shown: {error!r})")
    finally:
        browser.terminate()
        try:
            browser.wait(10)
        except subprocess.TimeoutExpired:
            browser.kill()
        shutil.rmtree(profile, ignore_errors=True)


if __name__ == "__main__":
    main()
