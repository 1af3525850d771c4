"""The ``[view]`` section: the top view and the live view (``avapp.view``)."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass

from avapp.configload import Settings, invalid, setting

NO_TOKEN = "none"
# A token guards a car on a shared Wi-Fi: shorter than this is guessable.
MIN_TOKEN_CHARS = 16


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address, or ``localhost``) is a loopback address (IPv4-mapped IPv6 included)."""
    if host == "localhost":
        return True
    try:
        address = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return address.ipv4_mapped.is_loopback
    return address.is_loopback


@dataclass(frozen=True, kw_only=True)
class ViewConfig(Settings):
    enabled: bool = setting(False, help="serve the live view (and compute the top view) during a run")
    bind: str = setting(
        "127.0.0.1",
        help="address the live view listens on; anything but loopback (e.g. 0.0.0.0 for the car's Wi-Fi) needs a token",
    )
    port: int = setting(8080, min=0, max=65535, help="TCP port of the live view (0: any free port)")
    token: str = setting(
        NO_TOKEN,
        help='secret every request must carry (?token=... or "Authorization: Bearer ..."), at least 16 characters;'
        ' "env:NAME" reads it from the environment variable NAME; "none": no token (loopback only)',
    )
    topview_rate_hz: float = setting(10.0, unit="Hz", above=0.0, max=60.0, help="top-view frames per second")
    topview_size_px: int = setting(480, unit="px", min=64, max=2048, help="side of the square top view")
    topview_range_m: float = setting(
        2.4, unit="m", above=0.0, max=50.0, help="floor shown ahead, behind and to each side of the car's centre"
    )
    path_length_m: float = setting(
        1.5, unit="m", above=0.0, max=50.0, help="length of the path drawn for the current steering"
    )
    jpeg_quality: int = setting(80, unit="1", min=10, max=100, help="JPEG quality of the top-view stream")
    status_rate_hz: float = setting(
        10.0, unit="Hz", above=0.0, max=50.0, help="status updates and camera frames sent to the page per second"
    )
    rig: str = setting(
        "vehicle", help='camera rig of the top view: "vehicle" = the rig named after the vehicle profile, or a rig'
    )
    homography_dir: str = setting(
        "none",
        help="folder of avapp topview-calibrate files (<pair>.yaml): each replaces that pair's pose in the top view"
        ' ("none": the rig\'s poses)',
    )
    max_clients: int = setting(
        16, unit="1", min=1, max=64, help="connections served at once (more get 503); a page holds two open"
    )

    def resolved_token(self) -> str | None:
        """The token in force (read from the environment for ``env:NAME``), None for no token."""
        if self.token == NO_TOKEN:
            return None
        if self.token.startswith("env:"):
            value = os.environ.get(self.token[4:], "")
            return value or None
        return self.token

    def validate(self) -> None:
        if self.token != NO_TOKEN and not self.token.startswith("env:") and len(self.token) < MIN_TOKEN_CHARS:
            raise invalid(self, "token", f'must have at least {MIN_TOKEN_CHARS} characters (or be "none")')
        if self.enabled and not is_loopback(self.bind) and self.token == NO_TOKEN:
            raise invalid(self, "bind", f"{self.bind!r} is not a loopback address: set view.token")
