"""The HTTP client of the openai backend: an answer's body read with a bound on its size,
before and after it is inflated (a gzip bomb of 1 MB inflates to 1 GiB)."""

from __future__ import annotations

import zlib

__all__ = ["MAX_ANSWER_BYTES", "AnswerTooLarge", "bounded_http_client"]

# a chat completion whose content is at the answer cap (100 000 characters), escaped, fits
MAX_ANSWER_BYTES = 1_000_000
_WBITS = {"gzip": 16 + zlib.MAX_WBITS, "x-gzip": 16 + zlib.MAX_WBITS, "deflate": zlib.MAX_WBITS}


class AnswerTooLarge(Exception):
    """An answer's body, sent or inflated, is over MAX_ANSWER_BYTES, or in an encoding not
    read here."""


def inflate(body: bytes, encoding: str, limit: int = MAX_ANSWER_BYTES) -> bytes:
    """``body`` decoded from its Content-Encoding (identity, gzip or deflate), at most
    ``limit`` bytes of it (AnswerTooLarge past that)."""
    encoding = encoding.strip().lower() or "identity"
    if encoding == "identity":
        return body
    if encoding not in _WBITS:
        raise AnswerTooLarge(f"the answer is in the encoding {encoding!r}, which is not read")
    try:
        decoder = zlib.decompressobj(_WBITS[encoding])
        out = decoder.decompress(body, limit + 1)
        if encoding == "deflate" and not out and body:  # a raw deflate stream, no zlib header
            decoder = zlib.decompressobj(-zlib.MAX_WBITS)
            out = decoder.decompress(body, limit + 1)
    except zlib.error as err:
        raise AnswerTooLarge(f"the answer's {encoding} body cannot be inflated: {err}") from None
    if len(out) > limit or decoder.unconsumed_tail:
        raise AnswerTooLarge(f"the answer inflates to more than {limit} bytes")
    return out


def bounded_http_client(timeout_s: float):
    """An ``httpx2.Client`` (what the ``openai`` client runs on) whose responses are read
    whole, at most MAX_ANSWER_BYTES as sent and as inflated (AnswerTooLarge, the cause of
    the client's connection error, past that); it asks for gzip or deflate only."""
    import httpx2
    from openai import DefaultHttpxClient

    class BoundedTransport(httpx2.BaseTransport):
        def __init__(self) -> None:
            self.inner = httpx2.HTTPTransport()

        def handle_request(self, request: httpx2.Request) -> httpx2.Response:
            request.headers["Accept-Encoding"] = "gzip, deflate"
            response = self.inner.handle_request(request)
            try:
                body = bytearray()
                for chunk in response.stream:
                    body += chunk
                    if len(body) > MAX_ANSWER_BYTES:
                        raise AnswerTooLarge(f"the answer is over {MAX_ANSWER_BYTES} bytes")
            finally:
                response.close()
            plain = inflate(bytes(body), response.headers.get("content-encoding", ""))
            headers = [(k, v) for k, v in response.headers.raw
                       if k.lower() not in (b"content-encoding", b"content-length")]
            return httpx2.Response(response.status_code, headers=headers, content=plain,
                                   extensions=response.extensions, request=request)

        def close(self) -> None:
            self.inner.close()

    return DefaultHttpxClient(transport=BoundedTransport(), timeout=timeout_s)
