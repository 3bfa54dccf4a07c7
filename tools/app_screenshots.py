"""Screenshots of the scene in a Foxglove-compatible app (a Lichtblick web build) in headless Chromium: a
converted file with its scored file, and the live view, each in a 3D panel whose display frame is `map`.

The app and the files are served from one local HTTP server (with byte ranges, which the app's remote-file
reader asks for); the app opens them from its URL (`?ds=remote-file&ds.url=...`, or
`?ds=foxglove-websocket&ds.url=ws://...` for `unloc view`) with a layout it fetches (`layoutUrl`): one 3D
panel, display frame `map`, every topic shown.

  pip install playwright          # the Python package only; the browser is the system's Chromium
  python tools/app_screenshots.py --app /path/to/lichtblick/web/.webpack --out docs/img \\
      --files drive.mcap scored.mcap [--ws ws://127.0.0.1:8765] [--chromium /usr/bin/chromium-headless-shell]
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import functools
import json
import re
import sys
import tempfile
import threading
import time
from http import HTTPStatus
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import ClassVar
from urllib.parse import quote, urlencode

PANEL = "3D!scene"
RANGE = re.compile(r"bytes=(\d*)-(\d*)$")


class RangeHandler(SimpleHTTPRequestHandler):
    """The app's static files, and `extra` (URL path -> file: the MCAP files, the layouts) beside them, with
    single byte ranges (206), which the app's MCAP reader asks for."""

    extra: ClassVar[dict[str, Path]] = {}

    def translate_path(self, path: str) -> str:
        mapped = self.extra.get(path.split("?", 1)[0])
        return str(mapped) if mapped is not None else super().translate_path(path)

    def log_message(self, format: str, *args: object) -> None:
        pass

    def end_headers(self) -> None:
        self.send_header("Accept-Ranges", "bytes")
        super().end_headers()

    def do_GET(self) -> None:
        with contextlib.suppress(ConnectionError):  # the browser closed the page mid-transfer
            self._get()

    def _get(self) -> None:
        match = RANGE.match(self.headers.get("Range", "").strip())
        path = Path(self.translate_path(self.path))
        if match is None or not path.is_file():
            super().do_GET()
            return
        size = path.stat().st_size
        first, last = match.groups()
        start = int(first) if first else max(0, size - int(last or 0))
        end = min(size - 1, int(last)) if first and last else size - 1
        if start >= size or start > end:
            self.send_error(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
            return
        self.send_response(HTTPStatus.PARTIAL_CONTENT)
        self.send_header("Content-Type", self.guess_type(str(path)))
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        with path.open("rb") as f:
            f.seek(start)
            left = end - start + 1
            while left > 0:
                chunk = f.read(min(left, 1 << 20))
                if not chunk:
                    break
                self.wfile.write(chunk)
                left -= len(chunk)


def layout(topics: list[str], target: tuple[float, float, float], distance: float) -> dict:
    """One 3D panel in `map`, every topic shown (point clouds kept for 10 s), the camera looking down at
    `target` (map coordinates) from `distance` m."""
    shown: dict[str, dict] = {t: {"visible": True} for t in topics}
    for t in topics:
        if t.startswith(("/velodyne", "/lms", "/ldmrs", "/lidar")):
            shown[t].update(decayTime=10, pointSize=3)
    config = {
        "followTf": "map", "followMode": "follow-none",
        "cameraState": {"distance": distance, "perspective": True, "phi": 45, "thetaOffset": 30,
                        "target": [0, 0, 0], "targetOffset": list(target), "targetOrientation": [0, 0, 0, 1],
                        "fovy": 45, "near": 0.5, "far": 5000},
        "scene": {"transforms": {"showLabel": True, "axisScale": 1.5, "labelSize": 0.4,
                                 "enablePreloading": True}},
        "transforms": {},
        "topics": shown,
        "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "frameId": "map", "size": 100,
                            "divisions": 20, "position": [target[0], target[1], target[2] - 1.5]}},
    }
    return {"configById": {PANEL: config}, "layout": PANEL, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1.0}}


def file_topics(paths: list[Path]) -> list[str]:
    """Every topic of the files."""
    from unloc_stream.mcap.reader import McapReader

    topics: set[str] = set()
    for p in paths:
        with McapReader(p) as r:
            topics.update(r.topics())
    return sorted(topics)


def vehicle_at(path: Path, fraction: float) -> tuple[int, tuple[float, float, float]]:
    """The log time `fraction` into the file's /tf map -> base_link, and the vehicle's map position then."""
    from unloc_stream.mcap.reader import read_all

    tf = [m for m in read_all(path, ["/tf"]) if (m.parent_frame_id, m.child_frame_id) == ("map", "base_link")]
    if not tf:
        raise SystemExit(f"app_screenshots: {path}: no /tf map -> base_link (convert it again)")
    m = tf[min(len(tf) - 1, int(fraction * len(tf)))]
    return m.timestamp_ns, (float(m.translation[0]), float(m.translation[1]), float(m.translation[2]))


def rfc3339(ns: int) -> str:
    """A log time as the app's `time` URL parameter."""
    sec, nsec = divmod(ns, 1_000_000_000)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(sec)) + f".{nsec:09d}Z"


def serve(root: Path, extra: dict[str, Path]) -> tuple[ThreadingHTTPServer, int]:
    """Serve `root` and `extra` (URL path -> file) on a free loopback port from a thread."""
    handler = type("Handler", (RangeHandler,), {"extra": dict(extra)})
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(root)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, server.server_address[1]


def shoot(chromium: str, url: str, out: Path, wait_s: float, log: list[str]) -> None:
    """Open `url`, give the app `wait_s` to load and draw, and write the page to `out`."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, args=[
            "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.on("console", lambda m: log.append(f"{m.type}: {m.text}"))
            page.on("pageerror", lambda e: log.append(f"pageerror: {e}"))
            page.goto(url, wait_until="load", timeout=120_000)
            page.wait_for_selector("canvas", timeout=int(wait_s * 1000))
            time.sleep(wait_s)
            # Through CDP: a page busy drawing a live stream may never let Playwright's own wait for
            # fonts finish.
            shot = page.context.new_cdp_session(page).send("Page.captureScreenshot", {"format": "png"})
            out.write_bytes(base64.b64decode(shot["data"]))
        finally:
            browser.close()


def main(argv: list[str] | None = None) -> int:
    """Serve the app, open each scene and write its PNG; 0 on success, 2 on a missing input."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--app", type=Path, required=True, help="the built web app (its index.html folder)")
    parser.add_argument("--files", type=Path, nargs="*", default=[], help="MCAP files opened together")
    parser.add_argument("--ws", help="also the live view at this ws:// URL (`unloc view`)")
    parser.add_argument("--out", type=Path, default=Path("docs/img"), help="folder of the PNGs")
    parser.add_argument("--chromium", default="/usr/bin/chromium-headless-shell", help="the browser binary")
    parser.add_argument("--wait", type=float, default=25.0, help="seconds to let the app load and draw")
    parser.add_argument("--distance", type=float, default=40.0, help="camera distance (m)")
    parser.add_argument("--at", type=float, default=0.5,
                        help="where in the first file to look, as a fraction of its /tf (default 0.5)")
    parser.add_argument("--target", type=lambda v: tuple(float(x) for x in v.split(",")),
                        help="X,Y,Z in map the live view's camera looks at (default: the first file's "
                             "vehicle at --at)")
    args = parser.parse_args(argv)
    if not (args.app / "index.html").is_file():
        print(f"app_screenshots: {args.app}: no index.html (build the app first)", file=sys.stderr)
        return 2
    for p in args.files:
        if not p.is_file():
            print(f"app_screenshots: {p}: no such file", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        extra = {f"/unloc/{quote(p.name)}": p.resolve() for p in args.files}
        shots = []
        if args.files:
            at, target = vehicle_at(args.files[0], args.at)
            Path(tmp, "files.json").write_text(json.dumps(layout(file_topics(args.files), target,
                                                                 args.distance)))
            extra["/unloc/layout_files.json"] = Path(tmp, "files.json")
            urls = [("ds.url", f"/unloc/{quote(p.name)}") for p in args.files]
            shots.append(([("ds", "remote-file"), *urls, ("layoutUrl", "/unloc/layout_files.json"),
                           ("time", rfc3339(at))], args.out / "app_files_map.png"))
        if args.ws:
            if args.target is None and not args.files:
                parser.error("--ws needs --target X,Y,Z (the vehicle's map position) or --files")
            live_target = args.target or vehicle_at(args.files[0], args.at)[1]
            live_topics = file_topics(args.files) if args.files else []
            Path(tmp, "live.json").write_text(json.dumps(layout(live_topics, live_target, args.distance)))
            extra["/unloc/layout_live.json"] = Path(tmp, "live.json")
            shots.append(([("ds", "foxglove-websocket"), ("ds.url", args.ws),
                           ("layoutUrl", "/unloc/layout_live.json")], args.out / "app_live_map.png"))
        server, port = serve(args.app, extra)
        base = f"http://127.0.0.1:{port}"
        log: list[str] = []
        try:
            for query, out in shots:
                query = [(k, base + v if v.startswith("/unloc/") else v) for k, v in query]
                url = f"{base}/?{urlencode([*query, ('openIn', 'web')])}"
                shoot(args.chromium, url, out, args.wait, log)
                print(f"{out}: {url}")
        finally:
            server.shutdown()
            for line in log[-40:]:
                print(line[:300], file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    raise SystemExit(main())
