"""The error tree: every bapcast error is a BapcastError and also a builtin (as PyAV's error.py)."""


class BapcastError(Exception):
    """Base of all bapcast errors."""


class BitstreamError(BapcastError, ValueError):
    """Untrusted bytes (a packet, a BDP message) could not be decoded."""


class ConfigError(BapcastError, ValueError):
    """A configuration value or command-line option is invalid."""


class InputError(BapcastError, ValueError):
    """An input file (video, images, rig, key points, BVH) is missing, unreadable or inconsistent."""


class TransportError(BapcastError, RuntimeError):
    """The Zenoh session could not be opened or an endpoint could not be reached."""
