"""Zenoh key expressions of bapcast, all in one place.

A stream ``<stream>`` publishes its BAP packets on ``bapcast/<stream>/bap`` and answers queries
for its Body Definition Parameters on ``bapcast/<stream>/bdp``; decoders that lost sync put
keyframe requests on ``bapcast/<stream>/keyframe``. Stream names are one key chunk:
1 to 64 characters of ``A-Z a-z 0-9 _ - .``, starting with a letter or digit.
"""

from __future__ import annotations

import re

ROOT = "bapcast"
_STREAM = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_KINDS = ("bap", "bdp", "keyframe")


def validate_stream(stream: str) -> str:
    """Return ``stream`` if it is a valid stream name, else raise ``ValueError``."""
    if not isinstance(stream, str) or not _STREAM.fullmatch(stream):
        raise ValueError(
            f"stream must be 1-64 characters of A-Z a-z 0-9 _ - . starting with a letter or "
            f"digit, got {stream!r}")
    return stream


def bap_key(stream: str) -> str:
    """Key of a stream's BAP packets: ``bapcast/<stream>/bap``."""
    return f"{ROOT}/{validate_stream(stream)}/bap"


def bdp_key(stream: str) -> str:
    """Key of a stream's BDP queryable (and its one-off publication): ``bapcast/<stream>/bdp``."""
    return f"{ROOT}/{validate_stream(stream)}/bdp"


def keyframe_key(stream: str) -> str:
    """Key of keyframe requests to a stream's encoder: ``bapcast/<stream>/keyframe``."""
    return f"{ROOT}/{validate_stream(stream)}/keyframe"


def all_bap_keys() -> str:
    """Key expression matching every stream's BAP packets: ``bapcast/*/bap``."""
    return f"{ROOT}/*/bap"


def all_bdp_keys() -> str:
    """Key expression matching every stream's BDP: ``bapcast/*/bdp``."""
    return f"{ROOT}/*/bdp"


def parse_key(key: str) -> tuple[str, str]:
    """Split a concrete bapcast key into ``(stream, kind)``, kind ``"bap"``, ``"bdp"`` or
    ``"keyframe"``.

    Raises ``ValueError`` when ``key`` is not one of bapcast's keys.
    """
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != ROOT or parts[2] not in _KINDS \
            or not _STREAM.fullmatch(parts[1]):
        raise ValueError(f"key must look like '{ROOT}/<stream>/bap' or '.../bdp', "
                         f"or '.../keyframe', got {key!r}")
    return parts[1], parts[2]
