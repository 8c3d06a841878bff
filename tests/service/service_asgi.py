"""Driving the service's ASGI app directly, with a request body pulled lazily chunk by chunk (the
TestClient reads a generator body whole before calling the app): how many bytes the app took is
then measurable."""
from __future__ import annotations

import asyncio
import json

__all__ = ["drive"]


def drive(client, chunks, headers: list[tuple[bytes, bytes]], query: bytes = b"",
          path: str = "/v1/reconstructions"):
    """Call the ASGI app with a body fed lazily from the iterable `chunks` (the last one is sent
    with more_body=False); return (status, json body, raw body, bytes the app pulled).

    Once the body is sent, `receive` waits for the response to end before it reports the
    disconnect, as a server does for a client that stays: a handler that polls
    `request.is_disconnected()` while a helper works (`service.offload`) otherwise saw the
    client gone whenever the helper took longer than one poll (a busy machine)."""
    consumed = {"bytes": 0}

    async def run():
        sent = []
        it = iter(chunks)
        pending = {"next": next(it, None)}
        done = asyncio.Event()

        async def receive():
            cur = pending["next"]
            if cur is None:
                await done.wait()
                return {"type": "http.disconnect"}
            pending["next"] = nxt = next(it, None)
            consumed["bytes"] += len(cur)
            return {"type": "http.request", "body": cur, "more_body": nxt is not None}

        async def send(message):
            sent.append(message)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                done.set()

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                 "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": query,
                 "headers": headers, "client": ("127.0.0.1", 1), "server": ("t", 80), "root_path": "",
                 "app": client.app, "state": {}}
        await client.app(scope, receive, send)
        return sent

    sent = client.portal.call(run)
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    raw = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return status, json.loads(raw or b"null"), raw, consumed["bytes"]
