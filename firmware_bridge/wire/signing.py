"""MAVLink 2 signing material: the secret key, the persisted timestamps, a link's config.

* :func:`load_signing_key` reads a 32-byte key from an owner-only file (32 raw
  bytes, 64 hex digits, or a passphrase hashed with SHA-256: MAVProxy's
  ``signing setup`` convention) and refuses anything that could have been
  swapped, read by others or mistyped.
* :class:`SigningTimestampStore` keeps our timestamp and each stream's across
  restarts, so a restart never reuses a timestamp and packets captured before
  it cannot be replayed after it.
* :class:`SigningConfig` is what a link needs: key, link id, store, the
  messages allowed unsigned.

Putting it on a pymavlink ``MAVLink`` object (with the guard against
pymavlink 2.4.50's order of checks) is :mod:`firmware_bridge.wire.signing_guard`.
The key never appears in messages, logs or reprs.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from firmware_bridge.wire.dialect import mavlink

#: Seconds between the Unix epoch and the MAVLink signing epoch (2015-01-01 UTC).
SIGNING_EPOCH = 1420070400
#: Messages accepted unsigned on a signed link (MAVLink: RADIO_STATUS only).
DEFAULT_ALLOW_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


class SigningError(Exception):
    """A signing key or state file that must not be used."""


def signing_timestamp_now() -> int:
    """Now in the signing clock: 10 us units since 2015-01-01 00:00:00 UTC."""
    return int(max(0.0, time.time() - SIGNING_EPOCH) * 100_000)


def _directory_of(p: Path) -> Path:
    """The directory holding ``p`` (``.`` for a bare file name)."""
    return p.parent if str(p.parent) else Path(".")


def _check_private_dir(what: str, d: Path) -> None:
    """SigningError unless ``d`` is a directory that only its owner (us or root) may write:
    a private key in a directory others can write could be swapped, and its state files
    planted (symlinks, loose copies) before we create them."""
    try:
        st = os.stat(d)
    except OSError as exc:
        raise SigningError(f"{what}: directory {d}: cannot stat ({exc.strerror})") from None
    if not stat.S_ISDIR(st.st_mode):
        raise SigningError(f"{what}: {d} is not a directory")
    if hasattr(os, "geteuid") and st.st_uid not in (os.geteuid(), 0):
        raise SigningError(f"{what}: directory {d} is owned by another user (uid {st.st_uid})")
    if st.st_mode & 0o022:
        raise SigningError(
            f"{what}: directory {d} has mode {stat.S_IMODE(st.st_mode):04o}: group or others "
            "may write it (and replace or plant files); allowed: a directory only its owner "
            "writes (chmod 700 or 755)"
        )


def _check_private_file(what: str, p: Path, st) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"{what} {p}: not a regular file (a symlink or a device is refused)")
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise SigningError(f"{what} {p}: not owned by this user (uid {os.geteuid()})")
    if st.st_mode & 0o077:
        raise SigningError(
            f"{what} {p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read or "
            "write it; allowed: owner only (chmod 600)"
        )


_HEX = frozenset(b"0123456789abcdefABCDEF")


def load_signing_key(path: str | os.PathLike) -> bytes:
    """The 32-byte secret key in ``path``; the file must be readable by its owner only.

    Accepted contents: 32 raw bytes, or text holding exactly 64 hex digits, or a
    passphrase whose SHA-256 is the key (MAVProxy's ``signing setup``
    convention).  Refused (``SigningError``): a missing or non-regular file
    (a symlink included), a file not owned by this user, one that group or
    others may read or write (mode & 0o077 != 0), a file in a directory that
    group or others may write, and text that is almost a hex key (only hex
    digits but not 64 of them, or 64 characters that are not all hex): a
    truncated or mistyped key must not silently become another key.  The key
    itself never appears in messages or logs.
    """
    p = Path(path)
    try:
        st = os.lstat(p)
    except OSError as exc:
        raise SigningError(f"signing key {p}: cannot stat ({exc.strerror})") from None
    _check_private_file("signing key", p, st)
    _check_private_dir(f"signing key {p}", _directory_of(p))
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as fh:
            raw = fh.read(4097)
    except OSError as exc:
        raise SigningError(f"signing key {p}: cannot read ({exc.strerror})") from None
    if len(raw) == 32:
        return bytes(raw)
    text = raw.strip()
    if not text:
        raise SigningError(f"signing key {p}: empty")
    n_hex = sum(c in _HEX for c in text)
    if n_hex == len(text) == 64:
        return bytes.fromhex(text.decode("ascii"))
    if n_hex == len(text) or (len(text) == 64 and n_hex >= 48):
        raise SigningError(
            f"signing key {p}: looks like a hex key but is not 64 hex digits "
            f"({len(text)} characters, {n_hex} of them hex); allowed: 32 raw bytes, exactly "
            "64 hex digits, or a passphrase that is not hex"
        )
    return hashlib.sha256(text).digest()


class SigningTimestampStore:
    """Persists the signing timestamps (ours and each stream's) in a JSON file.

    At start our timestamp is ``max(now, stored + 1)`` so that a restart never
    reuses one (and a wrong system clock cannot make us go backwards); stream
    timestamps are restored so that packets captured before a restart cannot be
    replayed after it.  The default file is ``<key file>.timestamps`` (the SITL
    keeps one per link: ``<key file>.link<i>.timestamps``).

    Refused with :class:`SigningError` (replay protection must never be reset
    silently): a directory that group or others may write, a file that is not a
    regular file owned by us with mode 0600, and a file that exists but is empty,
    not the JSON this class writes, or holds no timestamp.  A missing file
    starts afresh.  :meth:`save` writes a new temporary file in the same
    directory (``tempfile.mkstemp``: O_CREAT | O_EXCL, mode 0600, a fresh name,
    so a leftover or planted ``.tmp`` is never reused or followed), fsyncs it
    and renames it over the file (a rename replaces a planted symlink instead
    of following it).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.timestamp = 0
        self.streams: dict[tuple[int, int, int], int] = {}
        self.error: str | None = None
        _check_private_dir(f"signing timestamps {self.path}", _directory_of(self.path))
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise SigningError(
                f"signing timestamps {self.path}: cannot stat ({exc.strerror})"
            ) from None
        _check_private_file("signing timestamps", self.path, st)
        try:
            fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
            with os.fdopen(fd, "r", encoding="utf-8") as fh:
                data = json.loads(fh.read())
            timestamp = data["timestamp"]
            if isinstance(timestamp, bool) or not isinstance(timestamp, int) or timestamp <= 0:
                raise ValueError(f"timestamp {timestamp!r} is not a positive integer")
            streams = {}
            for k, v in dict(data.get("streams", {})).items():
                a, b, c = (int(x) for x in k.split(","))
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ValueError(f"stream {k}: timestamp {v!r}")
                streams[(a, b, c)] = v
        except (OSError, ValueError, TypeError, AttributeError, KeyError) as exc:
            raise SigningError(
                f"signing timestamps {self.path}: unusable ({type(exc).__name__}: {exc}); "
                "refusing to start with replay protection reset (remove the file only if you "
                "know why it is damaged)"
            ) from None
        self.timestamp = timestamp
        self.streams = streams

    def initial_timestamp(self) -> int:
        return max(signing_timestamp_now(), self.timestamp + 1)

    def save(self, timestamp: int, streams: dict) -> bool:
        data = {
            "timestamp": int(timestamp),
            "streams": {f"{a},{b},{c}": int(v) for (a, b, c), v in streams.items()},
        }
        d = _directory_of(self.path)
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(prefix=self.path.name + ".", suffix=".tmp", dir=d)
            with os.fdopen(fd, "w") as fh:
                json.dump(data, fh)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
            tmp = None
            return True
        except OSError as exc:
            self.error = f"signing timestamps {self.path}: cannot write ({exc.strerror})"
            return False
        finally:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass


@dataclass
class SigningConfig:
    """What a link needs to sign and verify: the key, our link id, the timestamp store."""

    key: bytes
    link_id: int = 0
    store: SigningTimestampStore | None = None
    allow_unsigned: frozenset = DEFAULT_ALLOW_UNSIGNED
    sign_outgoing: bool = True

    @classmethod
    def from_file(cls, path, link_id: int = 0, state_path=None) -> SigningConfig:
        key = load_signing_key(path)
        store = SigningTimestampStore(state_path or (str(path) + ".timestamps"))
        return cls(key=key, link_id=int(link_id) & 0xFF, store=store)

    def __repr__(self) -> str:  # never print the key
        return f"SigningConfig(link_id={self.link_id}, store={self.store and self.store.path})"
