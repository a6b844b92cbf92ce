"""A small OpenAI-compatible chat-completions server on 127.0.0.1 for tests (no network).

``FakeOpenAI(script)`` serves ``POST /v1/chat/completions``. Each request pops the next entry of
``script``; after that it takes the entries of ``cycle`` in turn (if given), else ``default``:

* ``"ok"``: answer with the rule-based estimator's JSON for the prompt (``n`` choices); a prompt
  that is not a GAPL prompt (gapl's provider check) gets ``{"ok": true}``
* ``"text:<content>"``: answer with that content
* ``"500"``, ``"429"`` (with ``Retry-After: 0``), ``"400"``: that status
* ``"sleep:<s>"``: wait that long, then answer ``ok`` (a client timeout)
* ``"truncate"``: send half of a valid body and close the connection
* ``"drip:<s>"``: send the status line and headers of a valid answer, then its body one byte every
  ``<s>`` seconds (a live server that never finishes within a client's timeout); ``disconnects``
  counts the requests whose client hung up before the answer was complete
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class FakeOpenAI:
    def __init__(self, script=None, default="ok", cycle=None):
        self.script = list(script or [])
        self.default = default
        self.cycle = list(cycle or [])
        self.requests: list[dict] = []
        self.headers: list[dict] = []
        self.disconnects = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                try:
                    self._post()
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout test)
                    with server._lock:
                        server.disconnects += 1

            def _post(self):
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"{}")
                with server._lock:
                    server.requests.append(body)
                    server.headers.append(dict(self.headers))
                    if server.script:
                        action = server.script.pop(0)
                    elif server.cycle:
                        action = server.cycle[(len(server.requests) - 1) % len(server.cycle)]
                    else:
                        action = server.default
                if action.startswith("sleep:"):
                    time.sleep(float(action.split(":", 1)[1]))
                    action = "ok"
                drip = None
                if action.startswith("drip:"):
                    drip, action = float(action.split(":", 1)[1]), "ok"
                if action in ("500", "429", "400"):
                    payload = json.dumps({"error": {"message": f"fake {action}", "type": "fake"}}).encode()
                    self.send_response(int(action))
                    if action == "429":
                        self.send_header("Retry-After", "0")
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                    return
                if action.startswith("text:"):
                    content = action[5:]
                else:
                    from gapl.llm.backends import rule_based_effects
                    from gapl.llm.prompt import extract_online_data

                    prompt = body["messages"][-1]["content"]
                    try:
                        effects = rule_based_effects(extract_online_data(prompt))
                    except (ValueError, KeyError):  # not a GAPL prompt (gapl's provider check): a short answer
                        content = '{"ok": true}'
                    else:
                        wrapped = body.get("response_format", {}).get("type") == "json_object"
                        content = json.dumps({"effects": effects} if wrapped else effects)
                n = int(body.get("n") or 1)
                payload = json.dumps({
                    "id": "chatcmpl-fake", "object": "chat.completion", "created": int(time.time()),
                    "model": body.get("model", "fake"),
                    "choices": [{"index": i, "message": {"role": "assistant", "content": content},
                                 "finish_reason": "stop"} for i in range(n)],
                    "usage": {"prompt_tokens": 100, "completion_tokens": 50, "total_tokens": 150},
                }).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                if drip is not None:
                    self.wfile.flush()
                    for i in range(len(payload)):
                        if server._stop.wait(drip):
                            return
                        self.wfile.write(payload[i:i + 1])
                        self.wfile.flush()
                    return
                if action == "truncate":
                    self.wfile.write(payload[: len(payload) // 2])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(payload)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.httpd.server_address[1]
        self.api_base = f"http://127.0.0.1:{self.port}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self.httpd.shutdown()
        self.httpd.server_close()
