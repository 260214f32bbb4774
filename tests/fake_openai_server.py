"""A real local HTTP server speaking the OpenAI chat-completions API, for the coach tests.

Stdlib only (``http.server``), 127.0.0.1, port 0. It records every request and answers from a
script: good replies, malformed ones, HTTP errors, a stall, a dropped connection.

Two ways to run it:

- in a thread of the test process: ``start_server()`` / the ``FakeServerState`` it serves, which a
  test can re-script between requests (``tests/test_vlm_coach.py``);
- as its own process: ``python tests/fake_openai_server.py SCRIPT.json`` prints ``PORT <n>`` and
  serves until killed; ``server_process(script)`` does that from a test and yields the base URL
  (``tests/test_coach_episode.py``). The script file is ``script_to_json``'s output.

Scripting: ``script`` is one queue for every request; ``by_kind`` holds a queue per request kind
(``"phase"``, ``"impedance"``, ``"combined"``; the kind is read from the ``response_format`` schema
name, or from the prompt when there is none); ``default`` answers a kind whose queues are empty.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

KINDS = ("phase", "impedance", "combined")


@dataclass
class Reply:
    """200 with a chat completion whose message content is ``content`` (None -> null)."""

    content: str | None
    stall_s: float = 0.0


@dataclass
class Status:
    """An HTTP error with an OpenAI-style error body."""

    code: int
    message: str = "scripted error"


@dataclass
class Drop:
    """Read the request, then close the connection without answering."""


Action = Reply | Status | Drop


@dataclass
class FakeServerState:
    script: list[Action] = field(default_factory=list)
    by_kind: dict[str, list[Action]] = field(default_factory=dict)
    default: dict[str, Action] = field(default_factory=dict)
    requests: list[dict[str, Any]] = field(default_factory=list)
    reject_json_schema: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)

    def next_action(self, body: dict[str, Any]) -> Action:
        if self.reject_json_schema and "response_format" in body:
            return Status(400, "response_format type 'json_schema' is not supported by this server")
        if self.script:
            return self.script.pop(0)
        kind = request_kind(body)
        queue = self.by_kind.get(kind)
        if queue:
            return queue.pop(0)
        if kind in self.default:
            return self.default[kind]
        return Status(500, "no scripted reply left")


def request_kind(body: dict[str, Any]) -> str:
    """``phase``, ``impedance`` or ``combined``: from the schema name, else from the prompt text."""
    schema = (body.get("response_format") or {}).get("json_schema") or {}
    name = str(schema.get("name", ""))
    for kind in KINDS:
        if name == f"{kind}_reply":
            return kind
    text = " ".join(
        part.get("text", "")
        for message in body.get("messages", [])
        for part in (message.get("content") if isinstance(message.get("content"), list) else [])
        if isinstance(part, dict)
    )
    if "Current phase:" in text:
        return "impedance"
    if '"K"' in text and '"phase"' in text:
        return "combined"
    return "phase"


class _Handler(BaseHTTPRequestHandler):
    server: FakeServer

    def log_message(self, format: str, *args: Any) -> None:  # silence stderr
        pass

    def _send_json(self, code: int, payload: dict[str, Any]) -> None:
        data = json.dumps(payload).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_POST(self) -> None:
        state = self.server.state
        body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", "0"))) or b"{}")
        with state.lock:
            state.requests.append(
                {"path": self.path, "headers": {k.lower(): v for k, v in self.headers.items()}, "body": body}
            )
            action = state.next_action(body)
        if isinstance(action, Drop):
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        if isinstance(action, Status):
            self._send_json(
                action.code, {"error": {"message": action.message, "type": "scripted", "code": action.code}}
            )
            return
        time.sleep(action.stall_s)
        with contextlib.suppress(OSError):  # the client may have given up (stall test)
            self._send_json(
                200,
                {
                    "id": "chatcmpl-test",
                    "object": "chat.completion",
                    "created": 0,
                    "model": body.get("model", "?"),
                    "choices": [
                        {
                            "index": 0,
                            "message": {"role": "assistant", "content": action.content},
                            "finish_reason": "stop",
                        }
                    ],
                    "usage": {"prompt_tokens": 100, "completion_tokens": 20, "total_tokens": 120},
                },
            )


class FakeServer(ThreadingHTTPServer):
    daemon_threads = True
    state: FakeServerState

    def handle_error(self, request: Any, client_address: Any) -> None:  # no tracebacks on stderr
        pass

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/v1"


def start_server(state: FakeServerState | None = None) -> FakeServer:
    """Serve in a daemon thread of this process; call ``shutdown()`` and ``server_close()`` after."""
    server = FakeServer(("127.0.0.1", 0), _Handler)
    server.state = state or FakeServerState()
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    return server


# --------------------------------------------------------------------------------------------------
# As a separate process


def _action_to_json(action: Action) -> dict[str, Any]:
    if isinstance(action, Reply):
        return {"reply": action.content, "stall_s": action.stall_s}
    if isinstance(action, Status):
        return {"status": action.code, "message": action.message}
    return {"drop": True}


def _action_from_json(data: dict[str, Any]) -> Action:
    if "reply" in data:
        return Reply(data["reply"], float(data.get("stall_s", 0.0)))
    if "status" in data:
        return Status(int(data["status"]), str(data.get("message", "scripted error")))
    return Drop()


def script_to_json(
    script: list[Action] | None = None,
    by_kind: dict[str, list[Action]] | None = None,
    default: dict[str, Action] | None = None,
) -> str:
    return json.dumps(
        {
            "script": [_action_to_json(a) for a in script or []],
            "by_kind": {k: [_action_to_json(a) for a in v] for k, v in (by_kind or {}).items()},
            "default": {k: _action_to_json(a) for k, a in (default or {}).items()},
        }
    )


def state_from_json(text: str) -> FakeServerState:
    data = json.loads(text)
    return FakeServerState(
        script=[_action_from_json(a) for a in data.get("script", [])],
        by_kind={k: [_action_from_json(a) for a in v] for k, v in data.get("by_kind", {}).items()},
        default={k: _action_from_json(a) for k, a in data.get("default", {}).items()},
    )


@contextlib.contextmanager
def server_process(script_json: str, workdir: Path) -> Iterator[tuple[str, Path]]:
    """Run the server as its own process; yields (base URL, path of its request log).

    The request log (one JSON object per line: kind, model, number of images, prompt text) is
    written by the server process as requests arrive.
    """
    script = workdir / "fake_server_script.json"
    script.write_text(script_json)
    log = workdir / "fake_server_requests.jsonl"
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), str(script), str(log)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        if not line.startswith("PORT "):
            raise RuntimeError(f"fake server did not start: {line!r}")
        yield f"http://127.0.0.1:{int(line.split()[1])}/v1", log
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _main(argv: list[str]) -> int:
    state = state_from_json(Path(argv[0]).read_text())
    log_path = Path(argv[1]) if len(argv) > 1 else None
    server = FakeServer(("127.0.0.1", 0), _Handler)
    server.state = state
    if log_path is not None:
        original = state.next_action

        def logged(body: dict[str, Any]) -> Action:
            action = original(body)
            content = body.get("messages", [{}])[0].get("content", [])
            entry = {
                "kind": request_kind(body),
                "model": body.get("model"),
                "images": sum(1 for p in content if isinstance(p, dict) and p.get("type") == "image_url"),
                "prompt": " ".join(p.get("text", "") for p in content if isinstance(p, dict)),
                "action": _action_to_json(action),
            }
            with log_path.open("a") as f:
                f.write(json.dumps(entry) + "\n")
            return action

        state.next_action = logged  # type: ignore[method-assign]
    print(f"PORT {server.server_address[1]}", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        server.serve_forever(poll_interval=0.05)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
