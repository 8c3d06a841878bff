"""Streaming uploads: a request body (raw or multipart) to a temporary file, counted and hashed on the way."""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import NamedTuple

from anyio import to_thread
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from .errors import ApiError, limit_error

__all__ = ["Upload", "receive_upload"]

_FLUSH_BYTES = 1 << 20
_MAX_FIELD_BYTES = 64 * 1024
_MULTIPART_SLACK = 1 << 20  # headers and boundaries around the file part


class Upload(NamedTuple):
    """A received upload: the temporary file, its size, sha256, the client's filename and the text fields."""

    path: Path
    nbytes: int
    sha256: str
    filename: str | None
    fields: dict[str, str]


class _Sink:
    """Counts, hashes and writes the cloud bytes, in 1 MiB batches off the event loop."""

    def __init__(self, path: Path, max_bytes: int):
        self.path, self.max_bytes = path, max_bytes
        self.f = open(path, "wb")
        self.h = hashlib.sha256()
        self.n = 0
        self.buf = bytearray()

    def add(self, data: bytes) -> None:
        self.n += len(data)
        if self.n > self.max_bytes:
            raise limit_error(413, "upload_too_large", "max_upload_bytes", self.max_bytes, self.n,
                              "the cloud upload (bytes received so far)")
        self.h.update(data)
        self.buf += data

    async def flush(self, force: bool = False) -> None:
        if self.buf and (force or len(self.buf) >= _FLUSH_BYTES):
            chunk, self.buf = bytes(self.buf), bytearray()
            await to_thread.run_sync(self.f.write, chunk)

    async def close(self) -> None:
        await self.flush(force=True)
        await to_thread.run_sync(self._close)

    def _close(self) -> None:
        self.f.flush()
        self.f.close()

    def discard(self) -> None:
        try:
            self.f.close()
        finally:
            self.path.unlink(missing_ok=True)


async def receive_upload(request: Request, tmp_path: Path, *, max_bytes: int) -> Upload:
    """Stream the request body to `tmp_path`, stopping with 413 the moment `max_bytes` is passed.

    A ``multipart/form-data`` body must hold the cloud in a file field named ``cloud``; its
    text fields are returned. Any other body is the cloud itself. On any error the
    temporary file is removed.

    Raises
    ------
    ApiError
        413 ``upload_too_large`` (declared Content-Length or bytes seen over `max_bytes`),
        422 ``missing_cloud`` / ``invalid_multipart``, 400 ``client_disconnected``.
    """
    ctype, opts = parse_options_header(request.headers.get("content-type", ""))
    multipart = ctype == b"multipart/form-data"
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit():
        slack = _MULTIPART_SLACK if multipart else 0
        if int(declared) > max_bytes + slack:
            raise limit_error(413, "upload_too_large", "max_upload_bytes", max_bytes, int(declared),
                              "the declared request body (Content-Length)")
    sink = _Sink(tmp_path, max_bytes)
    try:
        if multipart:
            filename, fields = await _multipart(request, sink, opts.get(b"boundary"))
        else:
            filename, fields = None, {}
            async for chunk in request.stream():
                if chunk:
                    sink.add(chunk)
                    await sink.flush()
        await sink.close()
    except ClientDisconnect:
        sink.discard()
        raise ApiError(400, "client_disconnected", "the client closed the connection during the upload")
    except BaseException:
        sink.discard()
        raise
    return Upload(tmp_path, sink.n, sink.h.hexdigest(), filename, fields)


async def _multipart(request: Request, sink: _Sink, boundary: bytes | None):
    if not boundary:
        raise ApiError(422, "invalid_multipart", "multipart/form-data body without a boundary parameter")
    state = {"name": None, "filename": None, "is_file": False, "header": b"", "headers": {}, "text": bytearray()}
    fields: dict[str, str] = {}
    seen = {"cloud": False, "filename": None}

    def on_part_begin():
        state.update(name=None, filename=None, is_file=False, headers={}, text=bytearray())

    def on_header_field(data, start, end):
        state["header"] = bytes(data[start:end]).lower()

    def on_header_value(data, start, end):
        h = state["header"]
        state["headers"][h] = state["headers"].get(h, b"") + bytes(data[start:end])

    def on_headers_finished():
        _, disp = parse_options_header(state["headers"].get(b"content-disposition", b""))
        name = disp.get(b"name", b"").decode("utf-8", "replace")
        filename = disp.get(b"filename")
        state["name"] = name
        state["filename"] = None if filename is None else filename.decode("utf-8", "replace")
        state["is_file"] = filename is not None
        if name == "cloud":
            if seen["cloud"]:
                raise ApiError(422, "invalid_multipart", "more than one 'cloud' part in the form")
            seen["cloud"], seen["filename"] = True, state["filename"]
        elif state["is_file"]:
            raise ApiError(422, "invalid_multipart", f"unexpected file field {name!r}; send the cloud as 'cloud'")

    def on_part_data(data, start, end):
        if state["name"] == "cloud":
            sink.add(bytes(data[start:end]))
        else:
            state["text"] += data[start:end]
            if len(state["text"]) > _MAX_FIELD_BYTES:
                raise ApiError(422, "invalid_multipart", f"form field {state['name']!r} is over 64 KiB")

    def on_part_end():
        if state["name"] and state["name"] != "cloud":
            fields[state["name"]] = state["text"].decode("utf-8", "replace")

    parser = MultipartParser(boundary, {
        "on_part_begin": on_part_begin, "on_header_field": on_header_field, "on_header_value": on_header_value,
        "on_headers_finished": on_headers_finished, "on_part_data": on_part_data, "on_part_end": on_part_end})
    async for chunk in request.stream():
        if chunk:
            try:
                parser.write(chunk)
            except ApiError:
                raise
            except Exception as exc:  # python-multipart's MultipartParseError and friends
                raise ApiError(422, "invalid_multipart", f"malformed multipart body: {exc}") from None
            await sink.flush()
    try:
        parser.finalize()
    except Exception as exc:
        raise ApiError(422, "invalid_multipart", f"malformed multipart body: {exc}") from None
    if not seen["cloud"]:
        raise ApiError(422, "missing_cloud", "the form has no file field named 'cloud'")
    return seen["filename"], fields
