"""Link URLs: which pymavlink URLs the bridge opens, checked before anything is opened.

A URL that is malformed raises :class:`LinkError` with one line saying why
(the CLI prints it and exits 2, no traceback).
"""

from __future__ import annotations

import ipaddress
import re
from pathlib import Path

#: URL schemes :func:`check_url` accepts (pymavlink's network forms).
URL_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
_HOSTNAME = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,62})(\.[A-Za-z0-9]([A-Za-z0-9-]{0,62}))*")


class LinkError(ValueError):
    """A link URL that is malformed or cannot be opened (one line, no traceback)."""


def check_url(url) -> str:
    """``url`` if it is a link this module can open, else :class:`LinkError` saying why.

    Network: ``udpin:HOST:PORT``, ``udpout:``, ``udp:``, ``tcp:``, ``tcpin:`` with
    HOST an IPv4 address (each octet <= 255), ``localhost`` or a host name, and
    PORT an integer in [1, 65535] (a listener, udpin / udp / tcpin, may take 0:
    any free port).  Serial: a device path ``/dev/...`` with an
    optional ``,BAUD`` (integer in [1, 10000000]).
    """
    allowed = (
        "udpin:|udpout:|udp:|tcp:|tcpin:HOST:PORT (PORT in [1, 65535]) or a serial "
        "device /dev/NAME[,BAUD]"
    )
    if not isinstance(url, str) or not url or url != url.strip():
        raise LinkError(f"link URL {url!r}: expected {allowed}")
    if url.startswith("/"):
        dev, sep, baud = url.partition(",")
        if sep and not (baud.isdigit() and 1 <= int(baud) <= 10_000_000):
            raise LinkError(f"link URL {url!r}: baud {baud!r} is not an integer in [1, 1e7]")
        if not Path(dev).exists():
            raise LinkError(f"link URL {url!r}: no such device {dev}")
        return url
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in URL_SCHEMES or not host or not port:
        raise LinkError(f"link URL {url!r}: expected {allowed}")
    lo = 0 if scheme in ("udpin", "udp", "tcpin") else 1  # a listener may take port 0
    if not (port.isdigit() and lo <= int(port) <= 65535):
        raise LinkError(f"link URL {url!r}: port {port!r} is not an integer in [{lo}, 65535]")
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise LinkError(f"link URL {url!r}: {host!r} is not an IPv4 address") from None
    elif not _HOSTNAME.fullmatch(host):
        raise LinkError(f"link URL {url!r}: {host!r} is not a host name or IPv4 address")
    return url
