"""A bounded cache of reference keys: what the network takes from a reference image, kept so that
an image that serves as a reference again (the neighbouring frames of a scan) is not run through
the feature extractor again.

Keys depend on the image alone (``mvs2d_contract.onnx_io``, format 3), so an entry is found by a
digest of the image and the working resolution it was resized to: of the decoded pixels
(:func:`image_digest`) or, for a reference the server still holds encoded, of its JPEG/PNG bytes
(:func:`encoded_digest`). Each engine has its own cache, so an entry never meets another model's
keys. Reusing an entry gives the same keys
the engine would compute again, to the rounding of the batch they were first computed in.
"""

import hashlib
import threading
from collections import OrderedDict

import numpy as np

ReferenceKeys = dict[str, np.ndarray]
"""``reference_keys_<stage>`` -> [c, h, w] float32 of one reference image."""


def image_digest(image: np.ndarray, white: float, size: tuple[int, int]) -> bytes:
    """What identifies a reference's keys: the decoded ``image`` (its dtype, shape and pixels),
    its ``white`` level and the working ``size`` (H, W) it is resized to. SHA-256: about
    0.6 ms for a 640x480 RGB uint8 image where the CPU has SHA extensions (BLAKE2b: 1.0 ms)."""
    digest = hashlib.sha256()
    digest.update(f"{image.dtype}|{image.shape}|{white!r}|{size}".encode())
    digest.update(np.ascontiguousarray(image).data)
    return digest.digest()


def encoded_digest(data: bytes, size: tuple[int, int]) -> bytes:
    """What identifies the keys of a reference sent encoded (JPEG or PNG bytes, decoded only on
    a miss): those bytes and the working ``size``. SHA-256 of a 640x480 JPEG: about 0.05 ms,
    against 1.75 ms to decode it (PNG: 0.26 against 6.8 ms; Intel Xeon with AMX, one core)."""
    digest = hashlib.sha256(f"encoded|{size}|".encode())
    digest.update(data)
    return digest.digest()


class ReferenceKeyCache:
    """Least-recently-used reference keys, at most ``max_bytes`` of arrays (0: keeps nothing).

    Thread-safe; counts the keys reused (``hits``) and computed (``computed``) for the metrics.
    """

    def __init__(self, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = max_bytes
        self._entries: OrderedDict[bytes, ReferenceKeys] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.computed = 0

    @property
    def bytes(self) -> int:
        """Bytes of arrays held now."""
        return self._bytes

    @property
    def keeps(self) -> bool:
        """Whether anything can be stored (a bound of 0 keeps nothing: no digest is needed)."""
        return self.max_bytes > 0

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, digest: bytes) -> ReferenceKeys | None:
        """The keys stored under ``digest`` (now the most recent), or None; counts a hit."""
        with self._lock:
            keys = self._entries.get(digest)
            if keys is None:
                return None
            self._entries.move_to_end(digest)
            self.hits += 1
            return keys

    def put(self, digest: bytes, keys: ReferenceKeys) -> None:
        """Store freshly computed ``keys`` (counted), dropping the least recently used entries to
        stay within the bound (keys larger than the bound are not stored)."""
        size = sum(v.nbytes for v in keys.values())
        with self._lock:
            self.computed += 1
            if size > self.max_bytes:
                return
            if digest in self._entries:
                self._entries.move_to_end(digest)
                return
            self._entries[digest] = keys
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, dropped = self._entries.popitem(last=False)
                self._bytes -= sum(v.nbytes for v in dropped.values())

    def clear(self) -> None:
        """Drop every entry and reset the counts."""
        with self._lock:
            self._entries.clear()
            self._bytes = 0
            self.hits = self.computed = 0
