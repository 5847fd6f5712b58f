#!/usr/bin/env python3
"""A local HTTP server for the remote-store benchmark: serves a folder with Range (206) and
HEAD, and waits DELAY_MS before each answer (added network latency).

Usage: python bench/serve_store.py FOLDER PORT [DELAY_MS]
"""

import http.server
import os
import sys
import time


class Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *a):
        pass

    def target(self):
        rel = self.path.split("?")[0].lstrip("/")
        if any(p in ("..", "") for p in rel.split("/")):
            return None
        p = os.path.join(ROOT, rel)
        return p if os.path.isfile(p) else None

    def answer(self, body):
        time.sleep(DELAY)
        p = self.target()
        if p is None:
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        size = os.path.getsize(p)
        lo, hi, status = 0, size, 200
        r = self.headers.get("Range")
        if r and r.startswith("bytes="):
            a, b = r[6:].split("-")
            if a == "":
                lo = max(size - int(b), 0)
            else:
                lo, hi = int(a), (min(int(b) + 1, size) if b else size)
            status = 206
        self.send_response(status)
        self.send_header("Content-Length", str(hi - lo if body else size))
        self.end_headers()
        if body:
            with open(p, "rb") as f:
                f.seek(lo)
                self.wfile.write(f.read(hi - lo))

    def do_GET(self):
        self.answer(True)

    def do_HEAD(self):
        self.answer(False)


if __name__ == "__main__":
    ROOT, port = sys.argv[1], int(sys.argv[2])
    DELAY = (float(sys.argv[3]) if len(sys.argv) > 3 else 0.0) / 1e3
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", port), Handler)
    srv.daemon_threads = True
    srv.serve_forever()
