"""The codec error base: bytes that break a wire protocol's rules.

Codecs raise a subclass of :class:`WireError`; drivers, which speak in
:class:`agent.ports.ProtocolError`, catch it where a malformed packet means a misbehaving
device and raise their own error instead.
"""

from __future__ import annotations


class WireError(ValueError):
    """A payload or telegram does not have the layout its protocol promises."""
