"""The loopback web server of ``octojax annotate``: the page and its JSON/PNG API.

Routes (``v`` is a view index; coordinates as in the config)::

    GET  /                           → /view/0
    GET  /view/<v>                   the page of view v (plain HTML/JS in ``page/``)
    GET  /static/<file>              the page's script and style
    GET  /api/session                the views: names, sizes, frames, window, levels, errors
    GET  /api/view/<v>/state         level, clicks, polygons, chosen segments, note
    POST /api/view/<v>/state         {level?, clicks?, proximal_polygon?, distal_polygon?}
    POST /api/view/<v>/toggle        {x, y, frame}: add or remove the segment under a click
    POST /api/view/<v>/propose       back to the automatic proposal
    GET  /api/view/<v>/composite.png the composite of frames (Fig. 8)
    GET  /api/view/<v>/frame.png?frame=F           a window frame at the pyramid's scale
    GET  /api/view/<v>/labels?level=S&frame=F      segment ids, int32 little-endian (h × w)
    GET  /api/view/<v>/preview.png   silhouette + initial backbone on a few frames
    POST /api/save                   write the [[annotation]] tables into the config

A user mistake answers 400 with ``{"error": message}``, shown in the page and printed on the
terminal. Requests are served on threads; the session's locks keep its state consistent and
its JAX work on one thread at a time, and a preview being computed does not hold up edits.
"""

from __future__ import annotations

import json
import sys
import threading
import traceback
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlparse

from octojax.errors import InputError
from octojax.io.annotate.session import AnnotationSession
from octojax.io.arrays import json_text

MAX_BODY = 1 << 24  # bytes: a request's JSON (clicks and polygons) is a few kB

_STATIC = {"annotate.js": "text/javascript; charset=utf-8",
           "annotate.css": "text/css; charset=utf-8"}


def _page(name: str) -> bytes:
    return resources.files("octojax.io.annotate").joinpath("page", name).read_bytes()


class AnnotationServer:
    """Serves one :class:`AnnotationSession` on 127.0.0.1 (``port=0``: a free port).

    ``start()`` serves from a background thread and ``stop()`` ends it, waiting for the
    requests in flight. ``log`` receives every message the terminal should see.
    """

    def __init__(self, session: AnnotationSession, port: int = 0, log=None):
        self.session = session
        self.log = log if log is not None else (lambda text: print(text, file=sys.stderr))
        self.saved = threading.Event()
        handler = type("Handler", (_Handler,), {"app": self})
        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), handler)
        # stop() waits for the requests in flight (a preview may be compiling): a thread left
        # inside XLA when the interpreter exits aborts the process
        self.httpd.daemon_threads = False
        self.httpd.block_on_close = True
        self._thread = None

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}"

    def view_urls(self) -> list[str]:
        return [f"{self.url}/view/{v}" for v in range(len(self.session.views))]

    def start(self) -> AnnotationServer:
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=10)


class _Handler(BaseHTTPRequestHandler):
    app: AnnotationServer
    protocol_version = "HTTP/1.1"
    timeout = 10  # s: idle keep-alive connections close, so stopping never waits on them

    def log_message(self, format, *args):  # quiet: the terminal shows only what matters
        pass

    # --- replies -------------------------------------------------------------------------

    def _send(self, status: int, body: bytes, ctype: str, headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, data, status: int = 200) -> None:
        self._send(status, json_text(data, indent=None).encode(), "application/json")

    def _error(self, message: str, status: int = 400) -> None:
        self.app.log(f"octojax annotate: {message}")
        self._json({"error": message}, status)

    def _body(self) -> dict:
        try:
            data = json.loads(self._raw or b"{}")
        except (ValueError, RecursionError) as err:  # (not UTF-8; nested too deep)
            raise InputError(f"the request is not JSON ({err}).") from None
        if not isinstance(data, dict):
            raise InputError("the request must be a JSON object.")
        return data

    # --- routing -------------------------------------------------------------------------

    def do_GET(self):
        self._route("GET")

    def do_POST(self):
        self._route("POST")

    def _route(self, method: str) -> None:
        url = urlparse(self.path)
        parts = [p for p in url.path.split("/") if p]
        query = {k: v[-1] for k, v in parse_qs(url.query).items()}
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            n = -1
        # the whole body is read before anything else: left on a keep-alive connection it
        # would be taken for the start of the next request (one too large closes it instead)
        self._raw = self.rfile.read(n) if 0 < n <= MAX_BODY else b""
        try:
            if n > MAX_BODY:  # (unread: the connection closes after the reply)
                self.close_connection = True
                return self._error(f"the request is too large ({n} bytes; at most {MAX_BODY}).",
                                   413)
            port = self.app.httpd.server_address[1]
            if self.headers.get("Host") not in (f"127.0.0.1:{port}", f"localhost:{port}"):
                return self._json({"error": "this server answers only to 127.0.0.1"}, 403)
            if n < 0:
                raise InputError("the request's Content-Length is not a number.")
            if method == "POST" and not (self.headers.get("Content-Type") or "").startswith(
                    "application/json"):  # a plain form from another site cannot post here
                return self._json({"error": "POST requests must send JSON"}, 415)
            if method == "GET" and parts == ["favicon.ico"]:
                self._send(204, b"", "image/x-icon")
            elif method == "GET" and not parts:
                self._send(302, b"", "text/plain", {"Location": "/view/0"})
            elif method == "GET" and len(parts) == 2 and parts[0] == "view":
                self._send(200, _page("index.html"), "text/html; charset=utf-8")
            elif method == "GET" and len(parts) == 2 and parts[0] == "static" \
                    and parts[1] in _STATIC:
                self._send(200, _page(parts[1]), _STATIC[parts[1]])
            elif parts[:1] == ["api"]:
                self._api(method, parts[1:], query)
            else:
                self._json({"error": f"no such page: {url.path}"}, 404)
        except InputError as err:
            self._error(str(err))
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as err:  # a bug: say so in the page and keep serving
            self.app.log(traceback.format_exc())
            self._error(f"internal error ({type(err).__name__}: {err}); see the terminal.", 500)

    def _api(self, method: str, parts: list[str], query: dict) -> None:
        app, session = self.app, self.app.session
        if parts == ["session"] and method == "GET":
            return self._json(session.info())
        if parts == ["save"] and method == "POST":
            with session.state_lock:
                path = session.save()
            text = f"saved the annotations of {len(session.views)} views to {path}"
            app.log(f"octojax annotate: {text}")
            app.saved.set()
            return self._json({"ok": True, "path": str(path), "message": text})
        if len(parts) != 3 or parts[0] != "view" or not parts[1].isascii() \
                or not parts[1].isdigit():
            return self._json({"error": f"no such API call: /api/{'/'.join(parts)}"}, 404)
        v, what = int(parts[1]), parts[2]
        if what == "preview.png" and method == "GET":
            return self._send(200, session.preview_png(v), "image/png")
        with session.state_lock:
            if what == "state" and method == "GET":
                return self._json(session.state(v))
            if what == "state" and method == "POST":
                return self._json(session.update(v, self._body()))
            if what == "toggle" and method == "POST":
                b = self._body()
                try:
                    # a click is in the nearest frame, as check_clicks rounds it
                    x, y, f = float(b["x"]), float(b["y"]), round(float(b["frame"]))
                except (KeyError, TypeError, ValueError, OverflowError):
                    raise InputError("toggle needs numbers x, y and frame.") from None
                return self._json(session.toggle(v, x, y, f))
            if what == "propose" and method == "POST":
                return self._json(session.propose(v))
            if what == "composite.png" and method == "GET":
                return self._send(200, session.composite_png(v), "image/png")
            if what in ("frame.png", "labels") and method == "GET":
                try:
                    frame = int(query["frame"])
                    level = int(query.get("level", 1))
                except (KeyError, ValueError):
                    raise InputError(f"{what} needs ?frame=F (and level=S).") from None
                if what == "frame.png":
                    return self._send(200, session.frame_png(v, frame), "image/png")
                data, w, h = session.labels_bytes(v, level, frame)
                return self._send(200, data, "application/octet-stream",
                                  {"X-Width": str(w), "X-Height": str(h)})
        return self._json({"error": f"no such API call: {method} /api/{'/'.join(parts)}"}, 404)
