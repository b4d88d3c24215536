"""A loopback HTTP server that speaks just enough of OpenAI's and Anthropic's wire protocols.

POST /v1/chat/completions answers like OpenAI's chat completions; POST /v1/messages like
Anthropic's Messages API. Replies come from a script (a list of `Step`), one per request, then
`default`; every request is recorded (path, headers, JSON body) for the tests to inspect.

Standard library only: http.server in a thread, bound to 127.0.0.1 on a free port.
"""

from __future__ import annotations

import base64
import io
import json
import threading
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


@dataclass
class Step:
    """One scripted answer: an HTTP error (status != 200) or a model reply text."""

    text: str = ""
    status: int = 200
    headers: dict[str, str] = field(default_factory=dict)
    anthropic_block: str = "auto"  # "tool", "text" or "auto" (tool when text is a JSON object)
    input_tokens: int = 100
    output_tokens: int = 50
    raw_body: bytes | None = None  # sent as the whole HTTP body instead of a protocol reply
    content_type: str = "application/json"


def rate_limited() -> Step:
    """A 429 asking to retry at once (Retry-After: 0; retry-after-ms for the SDKs' finer clock)."""
    return Step(status=429, headers={"Retry-After": "0", "retry-after-ms": "10"})


@dataclass
class Recorded:
    path: str
    headers: dict[str, str]
    body: dict


class VLMServer:
    def __init__(self, script: list[Step] | None = None, default: Step | None = None) -> None:
        self.script = list(script or [])
        self.default = default
        self.requests: list[Recorded] = []
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:  # quiet
                pass

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(length)
                try:
                    body = json.loads(raw or b"{}")
                except json.JSONDecodeError:
                    body = {"_raw": raw.decode("utf-8", "replace")}
                with server._lock:
                    server.requests.append(Recorded(self.path, dict(self.headers.items()), body))
                    step = server.script.pop(0) if server.script else server.default
                if self.path.rstrip("/").endswith("/chat/completions"):
                    kind = "openai"
                elif self.path.rstrip("/").endswith("/messages"):
                    kind = "anthropic"
                else:
                    self._send(404, {"error": {"message": f"no route {self.path}"}})
                    return
                if step is None:
                    self._send(500, {"error": {"message": "script exhausted"}})
                    return
                if step.status != 200:
                    error = {"type": "error", "error": {"type": "rate_limit_error", "message": "slow down"}}
                    self._send(step.status, error, step.headers)
                    return
                if step.raw_body is not None:
                    self._send_bytes(200, step.raw_body, step.content_type, step.headers)
                    return
                model = body.get("model", "test-model")
                payload = _openai(step, model) if kind == "openai" else _anthropic(step, model)
                self._send(200, payload, step.headers)

            def _send(self, status: int, payload: dict, headers: dict[str, str] | None = None) -> None:
                self._send_bytes(status, json.dumps(payload).encode(), "application/json", headers)

            def _send_bytes(
                self, status: int, data: bytes, content_type: str, headers: dict[str, str] | None = None
            ) -> None:
                self.send_response(status)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(data)))
                for key, value in (headers or {}).items():
                    self.send_header(key, value)
                self.end_headers()
                self.wfile.write(data)

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    def __enter__(self) -> VLMServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)


def _openai(step: Step, model: str) -> dict:
    return {
        "id": "chatcmpl-test",
        "object": "chat.completion",
        "created": 1700000000,
        "model": model,
        "choices": [
            {
                "index": 0,
                "message": {"role": "assistant", "content": step.text, "refusal": None},
                "finish_reason": "stop",
                "logprobs": None,
            }
        ],
        "usage": {
            "prompt_tokens": step.input_tokens,
            "completion_tokens": step.output_tokens,
            "total_tokens": step.input_tokens + step.output_tokens,
        },
    }


def _anthropic(step: Step, model: str) -> dict:
    block = step.anthropic_block
    parsed = None
    if block in ("auto", "tool"):
        try:
            parsed = json.loads(step.text)
        except json.JSONDecodeError:
            parsed = None
        if not isinstance(parsed, dict):
            parsed = None
    if parsed is not None and block != "text":
        content = [{"type": "tool_use", "id": "toolu_test", "name": "submit_weights", "input": parsed}]
        stop = "tool_use"
    else:
        content = [{"type": "text", "text": step.text}]
        stop = "end_turn"
    return {
        "id": "msg_test",
        "type": "message",
        "role": "assistant",
        "model": model,
        "content": content,
        "stop_reason": stop,
        "stop_sequence": None,
        "usage": {"input_tokens": step.input_tokens, "output_tokens": step.output_tokens},
    }


# --- helpers for the tests --------------------------------------------------------------------


def image_formats(body: dict) -> list[str]:
    """Decode every image of a recorded request (either protocol); return PIL's format names."""
    from PIL import Image

    out = []
    for message in body.get("messages", []):
        content = message.get("content")
        if not isinstance(content, list):
            continue
        for part in content:
            data = None
            if part.get("type") == "image_url":
                url = part["image_url"]["url"]
                header, _, b64 = url.partition(",")
                assert header.startswith("data:image/") and header.endswith(";base64"), header
                data = base64.b64decode(b64, validate=True)
            elif part.get("type") == "image":
                source = part["source"]
                assert source["type"] == "base64"
                data = base64.b64decode(source["data"], validate=True)
            if data is not None:
                with Image.open(io.BytesIO(data)) as im:
                    im.load()  # fully decodes: a truncated file fails here
                    out.append(im.format)
    return out
