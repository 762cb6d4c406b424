"""Percepts posted over REST: the same decoding and validation as the socket."""

from __future__ import annotations

from api.messages import Error, ErrorCode, Percepts
from server.ingest.session import decode_or_error

MSGPACK_CONTENT_TYPES = ("application/msgpack", "application/x-msgpack")


def decode_percepts(body: bytes, content_type: str, max_bytes: int) -> Percepts | Error:
    if content_type.split(";")[0].strip().lower() in MSGPACK_CONTENT_TYPES:
        payload: str | bytes = body
    else:
        try:
            payload = body.decode()
        except UnicodeDecodeError:
            return Error(code=ErrorCode.malformed, detail="JSON body is not UTF-8")
    message = decode_or_error(payload, max_bytes)
    if isinstance(message, Error) or isinstance(message, Percepts):
        return message
    return Error(code=ErrorCode.unexpected, message_type=message.type,
                 detail=f"expected percepts, got {message.type!r}")
