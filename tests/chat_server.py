"""A local OpenAI-protocol chat server that injects faults, for testing teacher backends.

`POST /v1/chat/completions` answers in the OpenAI response shape (id, object, created,
model, choices[0].message.{role, content}, finish_reason, usage) with whatever the
pluggable `responder(messages) -> str` says, after checking the Bearer key. A fault plan
(a FIFO queue: each request takes the next fault, if any) makes requests fail the ways
real endpoints do:

  429          rate limited, with Retry-After when the Fault carries one
  500, 503     server errors
  400          a bad request (not worth retrying)
  timeout      answer only after `delay_s` (longer than the client's timeout)
  truncated    Content-Length promises the whole body, half is sent, connection closed
  badjson      a complete HTTP response whose body is cut-off JSON
  notcompletion  200 with valid JSON that is not a completion (a proxy's error page)
  disconnect   the connection closes with no response at all
  malformed    200 with well-formed protocol but `malformed_text` as the content

It counts requests per prompt hash (sha256 of the canonical JSON of `messages`, as
cotdrive_jax.text.answer_cache.messages_hash computes it) and the most requests in
flight at once. Standard library only, so it also runs as a script:

    python tests/chat_server.py --port 8123 [--key K] [--delay 0.1]
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import itertools
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

Responder = Callable[[list[dict[str, Any]]], str]
FAULT_KINDS = ("429", "500", "503", "400", "timeout", "truncated", "badjson",
               "notcompletion", "disconnect", "malformed")


@dataclass(frozen=True)
class Fault:
    kind: str
    retry_after: str | None = None  # Retry-After header value for "429"
    delay_s: float = 1.0  # how long "timeout" stalls before answering

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; known: {FAULT_KINDS}")


def prompt_hash(messages: list[dict[str, Any]]) -> str:
    text = json.dumps(messages, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def echo_responder(messages: list[dict[str, Any]]) -> str:
    return f"echo[{len(messages)}]: {messages[-1]['content']}"


def _tokens(messages: list[dict[str, Any]]) -> int:
    return sum(len(str(m.get("content", "")).split()) for m in messages)


class ChatServer:
    """A fault-injecting chat-completions server on 127.0.0.1 in a background thread.

    Use as a context manager; `url` is the base URL to give a client (ends in /v1).
    """

    def __init__(self, *, responder: Responder = echo_responder, api_key: str = "test-key",
                 faults: Iterable[Fault | str] = (), delay_s: float = 0.0,
                 malformed_text: str = "Sure! Here is my analysis, without any sections.",
                 host: str = "127.0.0.1", port: int = 0) -> None:
        self.responder = responder
        self.api_key = api_key
        self.delay_s = delay_s
        self.malformed_text = malformed_text
        self._faults: collections.deque[Fault] = collections.deque()
        self.add_faults(*faults)
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self.requests = 0  # every POST that reached the handler
        self.attempts: collections.Counter[str] = collections.Counter()  # per prompt hash
        self.answered: collections.Counter[str] = collections.Counter()  # 200s fully sent
        self.bodies: list[dict[str, Any]] = []  # parsed request bodies, in arrival order
        self.log: list[tuple[str, str]] = []  # (prompt hash, what was done), arrival order
        self.in_flight = 0
        self.max_in_flight = 0
        self._httpd = ThreadingHTTPServer((host, port), _make_handler(self))
        self._httpd.daemon_threads = True  # a stalled "timeout" handler must not block exit
        self._httpd.block_on_close = False
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self._httpd.server_address[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def add_faults(self, *faults: Fault | str) -> None:
        for fault in faults:
            self._faults.append(fault if isinstance(fault, Fault) else Fault(fault))

    def pending_faults(self) -> int:
        return len(self._faults)

    def _next_fault(self) -> Fault | None:
        try:
            return self._faults.popleft()
        except IndexError:
            return None

    def start(self) -> ChatServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever,
                                        kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()

    def __enter__(self) -> ChatServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _make_handler(server: ChatServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: Any) -> None:  # keep test output clean
            pass

        def _send(self, status: int, payload: Any, *, headers: dict[str, str] | None = None,
                  body: bytes | None = None, cut: bool = False) -> None:
            data = body if body is not None else json.dumps(payload).encode("utf-8")
            # No longer in flight once the answer starts to go out: the client can only
            # start its next request after reading it, so counting it until the handler
            # returns would see one more in flight than the client ever has.
            self._leave()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            for name, value in (headers or {}).items():
                self.send_header(name, value)
            self.end_headers()
            self.wfile.write(data[: len(data) // 2] if cut else data)
            self.wfile.flush()
            self.close_connection = True

        def _error(self, status: int, message: str, kind: str, **headers: str) -> None:
            self._send(status, {"error": {"message": message, "type": kind, "code": None}},
                       headers=headers)

        def _leave(self) -> None:
            if getattr(self, "_counted", False):
                with server._lock:
                    server.in_flight -= 1
                self._counted = False

        def do_POST(self) -> None:  # noqa: N802 (the name http.server dispatches on)
            with server._lock:
                server.requests += 1
                server.in_flight += 1
                server.max_in_flight = max(server.max_in_flight, server.in_flight)
            self._counted = True
            try:
                self._handle()
            except (BrokenPipeError, ConnectionResetError):
                pass  # the client gave up (its timeout): nothing left to tell it
            finally:
                self._leave()

        def _handle(self) -> None:
            length = int(self.headers.get("Content-Length") or 0)
            raw = self.rfile.read(length)
            if not self.path.rstrip("/").endswith("/chat/completions"):
                return self._error(404, f"no route {self.path}", "invalid_request_error")
            if self.headers.get("Authorization") != f"Bearer {server.api_key}":
                return self._error(401, "Incorrect API key provided.", "invalid_request_error")
            try:
                request = json.loads(raw)
                messages = request["messages"]
                model = request["model"]
                if not messages or not all(isinstance(m, dict) and {"role", "content"} <= set(m)
                                           for m in messages):
                    raise ValueError("each message needs role and content")
            except (ValueError, KeyError, TypeError) as exc:
                return self._error(400, f"bad request body: {exc}", "invalid_request_error")
            digest = prompt_hash(messages)
            with server._lock:
                fault = server._next_fault()
                server.attempts[digest] += 1
                server.bodies.append(request)
                server.log.append((digest, fault.kind if fault else "ok"))
            if server.delay_s:
                time.sleep(server.delay_s)
            kind = fault.kind if fault else "ok"
            if kind == "429":
                headers = {"Retry-After": fault.retry_after} if fault.retry_after else {}
                return self._error(429, "Rate limit reached for requests.", "requests",
                                   **headers)
            if kind in ("500", "503", "400"):
                return self._error(int(kind), f"injected fault {kind}", "server_error")
            if kind == "disconnect":
                self.close_connection = True
                return None
            if kind == "timeout":
                time.sleep(fault.delay_s)
            if kind == "notcompletion":
                return self._send(200, {"status": "upstream unavailable"})
            try:
                content = (server.malformed_text if kind == "malformed"
                           else server.responder(messages))
            except Exception as exc:  # a broken responder shows up as a 500 with why
                return self._error(500, f"responder failed: {exc!r}", "server_error")
            completion = _completion(next(server._ids), model, messages, content)
            if kind in ("truncated", "badjson"):
                data = json.dumps(completion).encode("utf-8")
                if kind == "badjson":
                    data = data[: len(data) // 2]
                return self._send(200, None, body=data, cut=kind == "truncated")
            self._send(200, completion)
            with server._lock:
                server.answered[digest] += 1
            return None

    return Handler


def _completion(n: int, model: str, messages: list[dict[str, Any]], content: str) -> dict:
    prompt, answer = _tokens(messages), len(content.split())
    return {"id": f"chatcmpl-{n}", "object": "chat.completion", "created": int(time.time()),
            "model": model,
            "choices": [{"index": 0, "message": {"role": "assistant", "content": content},
                         "finish_reason": "stop"}],
            "usage": {"prompt_tokens": prompt, "completion_tokens": answer,
                      "total_tokens": prompt + answer}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--key", default="test-key", help="the Bearer key it accepts")
    parser.add_argument("--delay", type=float, default=0.0, help="seconds before each answer")
    parser.add_argument("--fault", action="append", default=[], choices=FAULT_KINDS,
                        help="queue a fault for the next request (repeatable, in order)")
    args = parser.parse_args(argv)
    server = ChatServer(api_key=args.key, delay_s=args.delay, faults=args.fault,
                        port=args.port).start()
    print(f"listening on {server.url}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    server.stop()
    print(f"served {server.requests} requests", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
