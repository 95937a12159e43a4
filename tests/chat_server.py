"""A real HTTP server on loopback speaking the OpenAI chat-completions protocol.

The stand-in for an LLM (none is reachable here). `script(request, n)` decides
each answer: it gets the decoded request body and the request's number, and
returns (status, reply text or error body, headers). `segment_like_an_llm`
answers a segmentation prompt correctly by reading the actions back out of it.
"""

from __future__ import annotations

import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer



def actions_in(request) -> list[str]:
    user = next(m["content"] for m in request["messages"] if m["role"] == "user")
    line = user.rsplit("Actions: ", 1)[1].strip()
    return [w.strip() for w in line.split(",")]


def goal_in(request) -> str:
    user = next(m["content"] for m in request["messages"] if m["role"] == "user")
    return re.findall(r"^Goal: (.*)$", user, re.M)[-1]


def is_retry(request) -> bool:
    return request["messages"][-1]["content"].startswith("Your answer cannot be used")


def segment_like_an_llm(request, size=3, python=True) -> str:
    words = actions_in(request)
    pieces = {f"{goal_in(request)}, part {i // size + 1}": words[i:i + size] for i in range(0, len(words), size)}
    body = repr(pieces) if python else json.dumps(pieces)
    return f"Here is the segmentation:\n```python\n{body}\n```"


class ChatServer:
    """`trickle_s`: send the reply one byte at a time, this far apart (a hostile endpoint); with
    `trickle_headers`, the status line and headers too."""

    def __init__(self, script, delay_s: float = 0.0, trickle_s: float = 0.0, trickle_headers: bool = False):
        self.script, self.delay_s, self.trickle_s = script, delay_s, trickle_s
        self.trickle_headers = trickle_headers
        self.requests: list[dict] = []
        self.headers: list[dict] = []
        self.in_flight = self.max_in_flight = 0
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                if self.path != "/v1/chat/completions":
                    self.send_error(404)
                    return
                request = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with server.lock:
                    server.requests.append(request)
                    server.headers.append(dict(self.headers))
                    n = len(server.requests)
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                try:
                    time.sleep(server.delay_s)
                    status, text, headers = server.script(request, n)
                finally:
                    with server.lock:
                        server.in_flight -= 1
                body = (json.dumps({"id": f"chatcmpl-{n}", "object": "chat.completion", "model": request["model"],
                                    "choices": [{"index": 0, "finish_reason": "stop",
                                                 "message": {"role": "assistant", "content": text}}]})
                        if status == 200 else json.dumps({"error": {"message": text}})).encode()
                try:
                    if server.trickle_headers:
                        head = (f"HTTP/1.1 {status} OK\r\nContent-Type: application/json\r\n"
                                f"Content-Length: {len(body)}\r\n\r\n").encode()
                        for i in range(len(head)):
                            self.wfile.write(head[i:i + 1])
                            self.wfile.flush()
                            time.sleep(server.trickle_s)
                        self.wfile.write(body)
                        return
                    self.send_response(status)
                    for k, v in (headers or {}).items():
                        self.send_header(k, v)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    if server.trickle_s:
                        for i in range(len(body)):
                            self.wfile.write(body[i:i + 1])
                            self.wfile.flush()
                            time.sleep(server.trickle_s)
                    else:
                        self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up on this reply, as it should on a hostile one

        class Server(ThreadingHTTPServer):
            # http.server listens with a queue of 5: eight clients connecting at once now and
            # then lose a SYN to a 1 s resend. Real endpoints queue far more (uvicorn: 2048).
            request_queue_size = 64

        self.httpd = Server(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()
