"""Recording a RealSense camera to a ``.bag`` through Open3D's ``o3d.t.io.RealSenseSensor``.

The bag is written to a temporary name beside ``out_bag`` and renamed when the capture ends, so
an interrupted capture never leaves a half-written file under the final name.
"""

from __future__ import annotations

import os
import time

from capture.errors import CaptureError, NoDeviceError


def realsense_devices() -> list:
    """Connected RealSense devices as Open3D lists them ([] when none, or no RealSense support)."""
    import open3d as o3d

    sensor_cls = getattr(o3d.t.io, "RealSenseSensor", None)
    if sensor_cls is None:
        return []
    devs = sensor_cls.enumerate_devices()
    return list(devs) if devs else []


def record(
    out_bag,
    seconds: float,
    *,
    width: int = 640,
    height: int = 480,
    fps: int = 30,
    serial: str | None = None,
    align_depth_to_color: bool = True,
    overwrite: bool = False,
) -> str:
    """Capture ``seconds`` of colour + depth from a RealSense camera into ``out_bag``; returns its path.

    Raises NoDeviceError (a CaptureError) when no RealSense device is connected, and CaptureError
    for a bad argument or an existing ``out_bag`` (unless ``overwrite``). Read the result with
    ``capture.open(out_bag)``.
    """
    import open3d as o3d

    out_bag = os.fspath(out_bag)
    if not out_bag.lower().endswith(".bag"):
        raise CaptureError(f"{out_bag}: the output must be a .bag file")
    if os.path.exists(out_bag) and not overwrite:
        raise CaptureError(f"{out_bag}: already exists (pass overwrite=True to replace it)")
    try:
        seconds = float(seconds)
    except (TypeError, ValueError):
        raise CaptureError(f"{out_bag}: seconds must be a number, got {seconds!r}") from None
    if not seconds > 0:
        raise CaptureError(f"{out_bag}: seconds must be positive, got {seconds!r}")
    if not hasattr(o3d.t.io, "RealSenseSensor"):
        raise NoDeviceError(f"{out_bag}: not written: this Open3D build has no RealSense support")
    if not realsense_devices():
        raise NoDeviceError(
            f"{out_bag}: not written: no RealSense device was found (is the camera "
            f"plugged in, on USB 3, and not in use by another program?)"
        )
    cfg = {
        "color_format": "RS2_FORMAT_RGB8",
        "color_resolution": f"{width},{height}",
        "depth_format": "RS2_FORMAT_Z16",
        "depth_resolution": f"{width},{height}",
        "fps": str(int(fps)),
    }
    if serial:
        cfg["serial"] = str(serial)
    tmp = out_bag[:-4] + ".part.bag"
    sensor = o3d.t.io.RealSenseSensor()
    try:
        if not sensor.init_sensor(o3d.t.io.RealSenseSensorConfig(cfg), 0, tmp):
            raise CaptureError(f"{out_bag}: not written: the RealSense camera rejected the configuration {cfg}")
        if not sensor.start_capture(True):
            raise CaptureError(f"{out_bag}: not written: the RealSense camera did not start")
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            sensor.capture_frame(True, align_depth_to_color)
        sensor.stop_capture()
        os.replace(tmp, out_bag)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return out_bag
