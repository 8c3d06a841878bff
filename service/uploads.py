"""Streaming uploads: a request body (raw or multipart) to a temporary file, counted and hashed on the way.

Limits, all enforced while the body streams in (nothing is held whole in memory):

* Every byte of the request body counts against ``max_bytes`` (``RECON_MAX_UPLOAD_BYTES``):
  multipart framing, part headers and text fields as well as the cloud. A declared
  Content-Length over it is refused before a byte is read, a body that grows past it is cut
  off the moment it does: 413 ``upload_too_large``.
* A form holds at most `MAX_FORM_PARTS` parts (the cloud and its text fields); parsing stops
  at the part after the last allowed one: 413 ``too_many_fields``.
* A text field holds at most `MAX_FIELD_BYTES`: 422 ``invalid_multipart``.
* A body must be whole: a form must end with its closing boundary, a body with a
  Content-Length must bring that many bytes (400 ``incomplete_body``); a client that goes away
  mid-body is 400 ``client_disconnected``. A truncated upload is never stored.
* Error messages quote client strings (field names, content types) clipped by `errors.clip`.
"""
from __future__ import annotations

import hashlib
import re
from contextlib import aclosing
from functools import lru_cache
from pathlib import Path
from typing import AsyncIterator, NamedTuple

from anyio import to_thread
from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header
from starlette.requests import ClientDisconnect, Request

from .errors import ApiError, clip, limit_error

__all__ = ["Upload", "receive_upload", "raw_media_types", "MAX_FORM_PARTS", "MAX_FIELD_BYTES"]

_FLUSH_BYTES = 1 << 20
#: Most parts a multipart form may hold: the cloud and up to 63 text fields (the parameters
#: number 14); the part after the last allowed one is answered 413 ``too_many_fields``.
MAX_FORM_PARTS = 64
#: Largest text field of a form, in bytes.
MAX_FIELD_BYTES = 64 * 1024
#: How much of a raw body is looked at to tell a multipart form sent under another type.
_SNIFF_BYTES = 1024
_LOOKS_MULTIPART = re.compile(rb"\s*--[^\r\n]{1,200}\r?\n(?:content-disposition|content-type)[ \t]*:", re.I)
_HOW_TO_SEND = ("send multipart/form-data with the file in field 'cloud', or the raw file as "
                "application/octet-stream with ?format=")


class Upload(NamedTuple):
    """A received upload: the temporary file, its size, sha256, the client's filename and the text fields."""

    path: Path
    nbytes: int
    sha256: str
    filename: str | None
    fields: dict[str, str]


@lru_cache(maxsize=1)
def raw_media_types() -> frozenset[str]:
    """Content types taken as a raw cloud body: application/octet-stream, text/plain and the
    media type of each cloud format of `reconstruction.io` (``MEDIA_TYPES``: application/x-ply,
    application/x-pcd, application/vnd.las, application/vnd.laszip, ...)."""
    from . import library

    return frozenset({"application/octet-stream", "text/plain",
                      *(library.media_type(f) for f in library.cloud_formats())})


class _Body:
    """The request body's chunks, every byte counted against the upload limit and, at the end,
    against the declared Content-Length."""

    def __init__(self, request: Request, max_bytes: int, declared: int | None):
        self.request, self.max_bytes, self.declared = request, max_bytes, declared
        self.n = 0

    async def chunks(self) -> AsyncIterator[bytes]:
        async for chunk in self.request.stream():
            if not chunk:
                continue
            self.n += len(chunk)
            if self.n > self.max_bytes:
                raise limit_error(413, "upload_too_large", "max_upload_bytes", self.max_bytes, self.n,
                                  "the request body (bytes received so far)")
            yield chunk
        if self.declared is not None and self.n != self.declared:
            raise ApiError(400, "incomplete_body", f"the request body ended after {self.n} bytes but its "
                           f"Content-Length declared {self.declared} (truncated upload?)")


class _Sink:
    """Counts, hashes and writes the cloud bytes, in 1 MiB batches off the event loop."""

    def __init__(self, path: Path):
        self.path = path
        self.f = open(path, "wb")
        self.h = hashlib.sha256()
        self.n = 0
        self.buf = bytearray()

    def add(self, data: bytes) -> None:
        self.n += len(data)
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


def _unsupported_type(ctype: str) -> ApiError:
    return ApiError(415, "unsupported_media_type", f"Content-Type {clip(ctype)} is not accepted: {_HOW_TO_SEND}")


async def receive_upload(request: Request, tmp_path: Path, *, max_bytes: int) -> Upload:
    """Stream the request body to `tmp_path`, stopping with 413 the moment `max_bytes` is passed.

    Every byte of the body counts against `max_bytes` (framing and text fields too). Accepted
    content types:

    * ``multipart/form-data`` (with a boundary): the cloud in the file field ``cloud``, at most
      `MAX_FORM_PARTS` parts in all; the text fields are returned.
    * a raw cloud body: no Content-Type, ``application/octet-stream``, ``text/plain`` or the
      media type of a cloud format (`raw_media_types`); the format comes from ?format= or is
      sniffed. A raw body that is in fact a multipart form is refused.
    * anything else (``application/x-www-form-urlencoded``, ``multipart/mixed`` and other
      ``multipart/*``, ``application/json``, ...): 415, before the body is read.

    On any error the temporary file is removed.

    Raises
    ------
    ApiError
        413 ``upload_too_large`` (declared Content-Length or bytes seen over `max_bytes`),
        413 ``too_many_fields`` (more than `MAX_FORM_PARTS` parts), 415 ``unsupported_media_type``,
        422 ``missing_cloud`` / ``invalid_multipart`` (malformed, or ended before its closing
        boundary), 400 ``incomplete_body`` (fewer bytes than the Content-Length) /
        ``client_disconnected``.
    """
    raw_type = request.headers.get("content-type", "")
    ctype_b, opts = parse_options_header(raw_type)
    ctype = ctype_b.decode("latin-1")
    multipart = ctype == "multipart/form-data"
    if ctype and not multipart and ctype not in raw_media_types():
        raise _unsupported_type(ctype)
    declared = request.headers.get("content-length")
    declared_n = int(declared) if declared is not None and declared.isdigit() else None
    if declared_n is not None and declared_n > max_bytes:
        raise limit_error(413, "upload_too_large", "max_upload_bytes", max_bytes, declared_n,
                          "the declared request body (Content-Length)")
    body = _Body(request, max_bytes, declared_n)
    sink = _Sink(tmp_path)
    try:
        if multipart:
            filename, fields = await _multipart(body, sink, opts.get(b"boundary"))
        else:
            filename, fields = None, {}
            await _raw(body, sink, ctype)
        await sink.close()
    except ClientDisconnect:
        sink.discard()
        raise ApiError(400, "client_disconnected", "the client closed the connection during the upload")
    except BaseException:
        sink.discard()
        raise
    return Upload(tmp_path, sink.n, sink.h.hexdigest(), filename, fields)


async def _raw(body: _Body, sink: _Sink, ctype: str) -> None:
    head = b""
    sniffed = False

    def sniff() -> None:
        if _LOOKS_MULTIPART.match(head):
            raise ApiError(415, "unsupported_media_type",
                           f"the body is a multipart form but its Content-Type is "
                           f"{clip(ctype) if ctype else 'absent'}: send it as multipart/form-data with its "
                           f"boundary and the file in field 'cloud', or send the raw file as "
                           f"application/octet-stream with ?format=")

    async with aclosing(body.chunks()) as chunks:
        async for chunk in chunks:
            if not sniffed:
                head += chunk[:_SNIFF_BYTES]
                if len(head) >= _SNIFF_BYTES:
                    sniffed = True
                    sniff()
            sink.add(chunk)
            await sink.flush()
    if not sniffed:
        sniff()


async def _multipart(body: _Body, sink: _Sink, boundary: bytes | None):
    if not boundary:
        raise ApiError(422, "invalid_multipart", "multipart/form-data body without a boundary parameter")
    state = {"name": None, "filename": None, "is_file": False, "header": b"", "headers": {}, "text": bytearray()}
    fields: dict[str, str] = {}
    seen = {"cloud": False, "filename": None, "parts": 0}

    def on_part_begin():
        seen["parts"] += 1
        if seen["parts"] > MAX_FORM_PARTS:
            raise ApiError(413, "too_many_fields", f"the form has more than {MAX_FORM_PARTS} parts (the cloud "
                           f"and its text fields); at most {MAX_FORM_PARTS} are accepted", limit_value=MAX_FORM_PARTS)
        state.update(name=None, filename=None, is_file=False, headers={}, text=bytearray())

    def on_header_begin():
        state["header"] = b""

    def on_header_field(data, start, end):  # called once per piece when a chunk splits the name
        state["header"] += bytes(data[start:end]).lower()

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
            raise ApiError(422, "invalid_multipart", f"unexpected file field {clip(name)}; send the cloud as 'cloud'")

    def on_part_data(data, start, end):
        if state["name"] == "cloud":
            sink.add(bytes(data[start:end]))
        else:
            state["text"] += data[start:end]
            if len(state["text"]) > MAX_FIELD_BYTES:
                raise ApiError(422, "invalid_multipart",
                               f"form field {clip(state['name'])} is over {MAX_FIELD_BYTES // 1024} KiB")

    def on_part_end():
        if state["name"] and state["name"] != "cloud":
            fields[state["name"]] = state["text"].decode("utf-8", "replace")

    parser = MultipartParser(boundary, {
        "on_part_begin": on_part_begin, "on_header_begin": on_header_begin, "on_header_field": on_header_field,
        "on_header_value": on_header_value, "on_headers_finished": on_headers_finished,
        "on_part_data": on_part_data, "on_part_end": on_part_end})
    async with aclosing(body.chunks()) as chunks:
        async for chunk in chunks:
            try:
                parser.write(chunk)
            except ApiError:
                raise
            except Exception as exc:  # python-multipart's MultipartParseError and friends
                raise ApiError(422, "invalid_multipart", f"malformed multipart body: {str(exc)[:200]}") from None
            await sink.flush()
    try:
        parser.finalize()
    except Exception as exc:
        raise ApiError(422, "invalid_multipart", f"malformed multipart body: {str(exc)[:200]}") from None
    # python-multipart's finalize() does not check that the body was whole: without this, a form
    # cut off mid-cloud was accepted with the part of the cloud that had arrived.
    if parser.state != MultipartState.END:
        raise ApiError(422, "invalid_multipart",
                       "the multipart body ended before its closing boundary (truncated upload?)")
    if not seen["cloud"]:
        raise ApiError(422, "missing_cloud", "the form has no file field named 'cloud'")
    return seen["filename"], fields
