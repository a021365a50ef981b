"""argparse value types shared by both command lines (``sim_bridge`` and ``flightctl``).

Each rejects bad text with a message argparse prints as ``error: argument --x: ...``.
"""

from __future__ import annotations

import argparse
import math


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite (got {text})")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0 (got {text})")
    return value


def non_negative_float(text: str) -> float:
    value = finite_float(text)
    if value < 0.0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (got {text})")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0 (got {value})")
    return value


def port(text: str) -> int:
    """A TCP/UDP port; 0 asks the OS for a free one."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be 0-65535 (got {value}; 0 picks a free port)")
    return value


def host_port(text: str) -> tuple[str, int]:
    """A peer to connect or send to: HOST:PORT with a real port (0 only means "any" when binding)."""
    host, sep, number = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (got {text!r})")
    value = port(number)
    if value == 0:
        raise argparse.ArgumentTypeError(f"a remote port must be 1-65535 (got 0 in {text!r})")
    return host, value
