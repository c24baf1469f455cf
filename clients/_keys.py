"""API keys on the client side: where the key comes from, which keys can be sent, and the
most of a key that a message or a ``repr`` may show.

A key is ``atdn_<8 hex>_<43 url-safe characters>``. Its first 13 characters (``atdn_`` and the
hex id) name the key without giving it away; nothing after them is ever shown.
"""

from __future__ import annotations

import os
import re

API_KEY_ENV = "ATDN_API_KEY"
KEY_ID_CHARS = 13
_KEY_ID = re.compile(r"atdn_[0-9a-fA-F]{8}")


def redact_api_key(key: str) -> str:
    """``atdn_1a2b3c4d…`` for a key of the service's format, a bare ``…`` for anything else
    (whose first characters might be the secret itself)."""
    return f"{key[:KEY_ID_CHARS]}…" if _KEY_ID.match(key) else "…"


def key_problem(key: str) -> str | None:
    """Why ``key`` cannot go in an ``Authorization`` header, or None when it can.

    Only visible ASCII is allowed: a space or newline (a key pasted from a file) or a non-ASCII
    character would be refused or mangled on the wire. The message never contains the key.
    """
    for position, ch in enumerate(key, start=1):
        if "!" <= ch <= "~":
            continue
        kind = "whitespace" if ch.isspace() else "a non-ASCII character" if ord(ch) > 127 else "a control character"
        return f"has {kind} at character {position} of {len(key)}; an API key is visible ASCII only"
    return None


def api_key_from_env() -> str | None:
    """``$ATDN_API_KEY``, or None when it is unset or empty."""
    return os.environ.get(API_KEY_ENV) or None
