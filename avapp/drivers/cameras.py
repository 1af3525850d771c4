"""The car's stereo cameras: their config section and how they are built.

One table per stereo pair of the shipped rigs (``[cameras.front]``, ``rear``,
``left``, ``right``): the driver (``v4l2``, ``csi`` or ``file``, from
``drivers/registry.py``; ``none`` for a camera not fitted), the device and
the frame rate. The image size comes from the rig's camera files
(``cameras.rig``): each eye's ``image_width`` x ``image_height``, the device
frame being both eyes side by side. ``build_cameras`` makes every camera of
the section, for the car platform and ``avapp smoke``.

This module imports no OpenCV at load (``avapp.config`` imports it); the
rig and the drivers are loaded when cameras are built.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from avapp.configload import Settings, section, setting

if TYPE_CHECKING:
    from avapp.drivers.base import Camera

CAMERA_DRIVERS = ("v4l2", "csi", "file", "none")


@dataclass(frozen=True, kw_only=True)
class CameraDeviceConfig(Settings):
    driver: str = setting(
        "v4l2", choices=CAMERA_DRIVERS, help="v4l2 (USB), csi (GStreamer), file (replay) or none (not fitted)"
    )
    device: str = setting(
        "/dev/video0",
        help="v4l2: a /dev/video path (udev: /dev/avapp-camera-NAME); csi: a sensor id; file: video, images or run log",
    )
    frame_rate_hz: float = setting(30.0, unit="Hz", above=0.0, max=240.0, help="frame rate asked of the device")


POSITIONS = ("front", "rear", "left", "right")


def _fitted(name: str) -> CameraDeviceConfig:
    return CameraDeviceConfig(device=f"/dev/avapp-camera-{name}")


def _table(name: str) -> dict[str, Any]:
    return section(f"the {name} stereo camera (the rig's pair {name!r})")


@dataclass(frozen=True, kw_only=True)
class CamerasConfig(Settings):
    rig: str = setting("r2g", help="camera rig (avapp/rigs/NAME or a rig.yaml): the image size of each pair")
    reconnect_s: float = setting(
        1.0, unit="s", above=0.0, max=60.0, help="a lost camera is reopened this often until it is back"
    )
    front: CameraDeviceConfig = field(default_factory=lambda: _fitted("front"), metadata=_table("front"))
    rear: CameraDeviceConfig = field(default_factory=lambda: _fitted("rear"), metadata=_table("rear"))
    left: CameraDeviceConfig = field(default_factory=lambda: _fitted("left"), metadata=_table("left"))
    right: CameraDeviceConfig = field(default_factory=lambda: _fitted("right"), metadata=_table("right"))

    @property
    def devices(self) -> dict[str, CameraDeviceConfig]:
        """The fitted cameras by pair name (driver other than "none")."""
        entries = {name: getattr(self, name) for name in POSITIONS}
        return {name: device for name, device in entries.items() if device.driver != "none"}


@dataclass(frozen=True)
class CameraSpec:
    """What a camera factory gets: the pair's name, its device entry, one eye's image size."""

    name: str
    device: CameraDeviceConfig
    width_px: int
    height_px: int
    reconnect_s: float
    time_origin_s: float = 0.0


def camera_specs(config: CamerasConfig, *, time_origin_s: float = 0.0) -> list[CameraSpec]:
    """One spec per configured device, its size from the rig; ``ConfigError`` naming a pair not in it."""
    from avapp.camera import load_rig
    from avapp.errors import ConfigError

    rig = load_rig(config.rig)
    specs = []
    for name, device in config.devices.items():
        try:
            pair = rig.pair(name)
        except KeyError as error:
            raise ConfigError(f"cameras.{name}: {error.args[0]}") from None
        specs.append(
            CameraSpec(name, device, pair.left.width_px, pair.left.height_px, config.reconnect_s, time_origin_s)
        )
    return specs


def build_cameras(config: CamerasConfig, shared: Any = None, *, time_origin_s: float = 0.0) -> dict[str, Camera]:
    """Every configured camera, by pair name, each through its registered factory."""
    from avapp.drivers.registry import driver_factory

    cameras: dict[str, Camera] = {}
    try:
        for spec in camera_specs(config, time_origin_s=time_origin_s):
            cameras[spec.name] = driver_factory("camera", spec.device.driver)(spec, shared)
    except BaseException:
        for camera in cameras.values():
            camera.close()
        raise
    return cameras


# Factories, ``factory(spec, shared) -> Camera`` (registered in drivers/registry.py).
def v4l2_camera(spec: CameraSpec, shared: Any) -> Camera:
    from avapp.drivers.v4l2 import V4L2StereoCamera

    del shared
    return V4L2StereoCamera(
        spec.name,
        spec.device.device,
        width_px=spec.width_px,
        height_px=spec.height_px,
        frame_rate_hz=spec.device.frame_rate_hz,
        reconnect_s=spec.reconnect_s,
        time_origin_s=spec.time_origin_s,
    )


def csi_camera(spec: CameraSpec, shared: Any) -> Camera:
    from avapp.drivers.csi import CsiCamera
    from avapp.errors import ConfigError

    del shared
    if not spec.device.device.isdigit():
        raise ConfigError(f"cameras.{spec.name}.device: a CSI sensor id (0, 1, ...), got {spec.device.device!r}")
    return CsiCamera(
        spec.name,
        spec.device.device,
        width_px=spec.width_px,
        height_px=spec.height_px,
        frame_rate_hz=spec.device.frame_rate_hz,
        reconnect_s=spec.reconnect_s,
        time_origin_s=spec.time_origin_s,
    )


def file_camera(spec: CameraSpec, shared: Any) -> Camera:
    from avapp.drivers.filecam import FileCamera

    del shared
    return FileCamera(
        spec.name,
        spec.device.device,
        frame_rate_hz=spec.device.frame_rate_hz,
        size=(2 * spec.width_px, spec.height_px),
        reconnect_s=spec.reconnect_s,
        time_origin_s=spec.time_origin_s,
    )
