"""The faceplate page over HTTP(S): the static files of ``static/`` and ``/config.json``.

No build step, no framework, nothing from a CDN: ``index.html``, ``faceplate.js`` and
``faceplate.css`` as they are in the package, and ``/config.json`` (the live server's URL, the
tanks, the tank's geometry and limits) made by the live node. The page talks the Foxglove
WebSocket protocol to the live server itself. Anything else is 404; only GET and HEAD.
"""
from __future__ import annotations

import json
import ssl
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

STATIC = Path(__file__).resolve().parent / "static"
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8"}
PAGES = {"/": "index.html", "/index.html": "index.html", "/faceplate.js": "faceplate.js",
         "/faceplate.css": "faceplate.css"}


class FaceplateServer:
    """Serves the page on ``host``:``port`` (0: any free port) in a thread of its own."""

    def __init__(self, host: str, port: int, config: Callable[[], dict], tls_cert: str | None = None,
                 tls_key: str | None = None) -> None:
        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - the http.server API
                self._answer(body=True)

            def do_HEAD(self) -> None:  # noqa: N802
                self._answer(body=False)

            def _answer(self, body: bool) -> None:
                path = self.path.split("?", 1)[0]
                if path == "/config.json":
                    data, kind = json.dumps(config()).encode(), "application/json"
                elif path in PAGES:
                    file = STATIC / PAGES[path]
                    data, kind = file.read_bytes(), CONTENT_TYPES[file.suffix]
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(data)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                if body:
                    self.wfile.write(data)

            def log_message(self, format: str, *args) -> None:  # noqa: A002 - quiet: the node logs what matters
                pass

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        scheme = "http"
        if tls_cert:
            context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            context.load_cert_chain(tls_cert, tls_key)
            self.httpd.socket = context.wrap_socket(self.httpd.socket, server_side=True)
            scheme = "https"
        self.url = f"{scheme}://{host}:{self.httpd.server_address[1]}/"
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="faceplate", daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
