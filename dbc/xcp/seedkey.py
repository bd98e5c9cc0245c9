"""GET_SEED / UNLOCK's key algorithm: a bench lock, not security.

It keeps a calibration tool from writing to a running loop by accident (a script that
forgot it was connected, a second tool on the bus); anyone who has read this file can
compute the key. Measurement and DAQ are open; only CAL/PAG is locked.

The seed is 4 random bytes, new for every GET_SEED. The key is the first 4 bytes of
HMAC-SHA256(secret, resource byte + seed), with the published bench secret
:data:`BENCH_SECRET` unless a node is configured with another. Seed and key both fit
one classic CAN frame (GET_SEED's response and UNLOCK carry at most MAX_CTO - 2 = 6
bytes), as ASAM MCD-1 XCP Part 2 §1.6.1.7-8 ("GET_SEED", "UNLOCK") lets them.
"""

from __future__ import annotations

import hashlib
import hmac

#: The published bench secret (docs/xcp.md).
BENCH_SECRET = b"ionspark-xcp-bench"
SEED_BYTES = 4
KEY_BYTES = 4


def xcp_key(seed: bytes, resource: int, secret: bytes = BENCH_SECRET) -> bytes:
    """The key that unlocks ``resource`` for ``seed``."""
    return hmac.new(secret, bytes([resource]) + bytes(seed), hashlib.sha256).digest()[:KEY_BYTES]


def pyxcp_seed_n_key(resource: int, seed: bytes) -> bytes:
    """:func:`xcp_key` with the bench secret, in the form pyxcp's
    ``General.seed_n_key_function`` takes (resource, seed) -> key."""
    return xcp_key(seed, resource)
