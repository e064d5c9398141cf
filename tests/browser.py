"""A real headless Chromium (Debian's /usr/bin/chromium), driven over the DevTools protocol, that
opens a static site from file:// and reports what a person would see on each page.

Chromium starts with a fresh profile and every background service off (no network is reached);
the protocol's websocket is websocket-client's. PageView holds a page's console errors (console
calls of level error, uncaught exceptions, failed loads), its images with their natural sizes,
its links and the text of its tables.
"""

from __future__ import annotations

import base64
import json
import subprocess
import time
import urllib.request
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote, urlparse

import websocket

CHROMIUM = Path("/usr/bin/chromium")
#: The page area a screenshot shows, px (width, height): a laptop's window.
VIEWPORT_PX = (1280, 900)
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--hide-scrollbars",
    "--window-size=1280,900",
    "--remote-debugging-port=0",
    "--remote-allow-origins=*",
)
#: Seconds to wait for Chromium to start, and for a page or a protocol answer.
START_TIMEOUT_S = 30.0
PAGE_TIMEOUT_S = 30.0
#: Settles once the document and every image in it are loaded or have failed.
SETTLED_SCRIPT = """new Promise(done => {
  const images = () => Promise.all([...document.images].map(i => i.complete ? 0 :
      new Promise(r => { i.addEventListener('load', r); i.addEventListener('error', r); })));
  const ready = () => document.readyState === 'complete' ? images().then(done)
                                                          : setTimeout(ready, 20);
  ready();
})"""
#: What the page tells: images (src, natural width and height, complete), links, tables' cells.
PAGE_SCRIPT = """JSON.stringify({
  images: [...document.images].map(i => [i.currentSrc || i.src, i.naturalWidth, i.naturalHeight,
                                         i.complete]),
  links: [...document.links].map(a => a.href),
  tables: [...document.querySelectorAll('table')].map(t => [...t.rows].map(
      r => [...r.cells].map(c => c.textContent.trim()))),
  title: document.title,
  text: document.body.innerText.length,
})"""


@dataclass
class PageView:
    url: str
    errors: list[str]
    images: list[tuple[str, int, int, bool]]
    links: list[str]
    tables: list[list[list[str]]]
    title: str
    text_length: int

    def cells(self) -> set[str]:
        """Every table cell's text on the page."""
        return {cell for rows in self.tables for row in rows for cell in row}


class Chromium:
    """One headless browser and one tab, for the life of a with block."""

    def __init__(self, profile: Path) -> None:
        if not CHROMIUM.is_file():
            raise RuntimeError(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run does)")
        self.profile = profile
        self.events: list[dict] = []
        self._next_id = 0

    def __enter__(self) -> Chromium:
        self.profile.mkdir(parents=True, exist_ok=True)
        self.process = subprocess.Popen(
            [str(CHROMIUM), *FLAGS, f"--user-data-dir={self.profile}", "about:blank"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (port_file.is_file() and port_file.read_text().strip()):
            if time.monotonic() > deadline or self.process.poll() is not None:
                self.process.kill()
                raise RuntimeError("Chromium did not open its DevTools port")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list") as answer:
            pages = [t for t in json.load(answer) if t["type"] == "page"]
        self.socket = websocket.create_connection(
            pages[0]["webSocketDebuggerUrl"], timeout=PAGE_TIMEOUT_S, suppress_origin=True
        )
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable")
        width, height = VIEWPORT_PX
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                  deviceScaleFactor=1, mobile=False)  # fmt: skip
        return self

    def __exit__(self, *exc: object) -> None:
        self.socket.close()
        self.process.terminate()
        self.process.wait(timeout=START_TIMEOUT_S)

    def call(self, method: str, **params) -> dict:
        """Send one protocol command and return its result; events met on the way are kept."""
        self._next_id += 1
        self.socket.send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv())
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            self.events.append(message)

    def _wait_for(self, event: str) -> None:
        deadline = time.monotonic() + PAGE_TIMEOUT_S
        while not any(e.get("method") == event for e in self.events):
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {event} within {PAGE_TIMEOUT_S} s")
            self.events.append(json.loads(self.socket.recv()))

    def open(self, url: str) -> PageView:
        """Load a page (until its load event: every image fetched) and read what it shows."""
        self.events.clear()
        self.call("Page.navigate", url=url)
        self._wait_for("Page.loadEventFired")
        self.call("Runtime.evaluate", expression=SETTLED_SCRIPT, awaitPromise=True)
        found = json.loads(
            self.call("Runtime.evaluate", expression=PAGE_SCRIPT, returnByValue=True)["result"][
                "value"
            ]
        )
        return PageView(
            url,
            self._errors(),
            [tuple(i) for i in found["images"]],
            found["links"],
            found["tables"],
            found["title"],
            found["text"],
        )

    def _errors(self) -> list[str]:
        errors = []
        for event in self.events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Runtime.consoleAPICalled" and params["type"] in ("error", "assert"):
                errors.append(f"console: {params['args']}")
            elif method == "Runtime.exceptionThrown":
                errors.append(f"exception: {params['exceptionDetails']}")
            elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
                errors.append(f"log: {params['entry']['text']} {params['entry'].get('url', '')}")
        return errors

    def screenshot(self, path: Path) -> Path:
        """The tab's current view (VIEWPORT_PX) as a PNG."""
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path


def file_path(url: str) -> Path:
    """A file:// URL's path (fragment and query dropped)."""
    parsed = urlparse(url)
    if parsed.scheme != "file":
        raise ValueError(f"{url}: not a file:// link (a static site links nothing else)")
    return Path(unquote(parsed.path))


def crawl(browser: Chromium, start: Path, within: tuple[Path, ...]) -> dict[Path, PageView]:
    """Every HTML page reachable by links from start inside the folders within, opened once."""
    seen: dict[Path, PageView] = {}
    queue = deque([start.resolve()])
    while queue:
        page = queue.popleft()
        if page in seen:
            continue
        view = browser.open(page.as_uri())
        seen[page] = view
        for href in view.links:
            target = file_path(href).resolve()
            inside = any(target.is_relative_to(folder.resolve()) for folder in within)
            if target.suffix == ".html" and inside and target not in seen and target.is_file():
                queue.append(target)
    return seen
