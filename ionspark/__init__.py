"""ionspark: closed-loop ion-sense spark-advance control over CAN (after Eriksson 1999)."""

from __future__ import annotations

from importlib import metadata

try:
    __version__ = metadata.version("ionspark")
except metadata.PackageNotFoundError:  # a source tree on sys.path, not installed
    __version__ = "0+unknown"
