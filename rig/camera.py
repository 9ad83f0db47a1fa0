"""Cameras behind one small protocol: ``capture(path, exposure_s=...)`` writes one image.

- :class:`Gphoto2Camera` drives a real camera with the ``gphoto2`` command (subprocess): set the
  shutter speed, capture, download to the path.
- :class:`SimulatedCamera` renders frames of the synthetic silk sample
  (:class:`silkjax.io.synthetic.SyntheticScene`) at the rig's current arm angles and filter state,
  as 16-bit TIFF. JAX is imported only when it renders.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable
from typing import Protocol

__all__ = ["Camera", "CameraError", "Gphoto2Camera", "SimulatedCamera"]


class CameraError(RuntimeError):
    """The camera did not deliver an image."""


class Camera(Protocol):
    """What a capture session needs from a camera."""

    def capture(self, path: str, *, exposure_s: float) -> None:
        """Take one exposure of `exposure_s` seconds and write the image to `path` (the
        session writes to a temporary path and renames it)."""
        ...


def _shutter(exposure_s: float) -> str:
    """gphoto2's shutterspeed value: ``1/50`` below a second, ``2`` or ``2.5`` above."""
    if exposure_s < 1:
        return f"1/{round(1 / exposure_s)}"
    return f"{exposure_s:g}"


class Gphoto2Camera:
    """A camera driven by the ``gphoto2`` command line tool (libgphoto2).

    **Arguments:** `executable` (default ``gphoto2`` on PATH); `port` (``--port``, e.g.
    ``usb:001,004``) when several cameras are attached; `timeout` seconds per capture;
    `run` the subprocess runner (tests inject one).
    """

    def __init__(
        self,
        *,
        executable: str = "gphoto2",
        port: str | None = None,
        timeout: float = 60.0,
        run: Callable = subprocess.run,
    ):
        self.executable, self.port, self.timeout, self._run = executable, port, timeout, run

    def command(self, path: str, exposure_s: float) -> list[str]:
        cmd = [self.executable]
        if self.port:
            cmd += ["--port", self.port]
        return cmd + [
            "--set-config-value",
            f"shutterspeed={_shutter(exposure_s)}",
            "--capture-image-and-download",
            "--filename",
            path,
            "--force-overwrite",
        ]

    def capture(self, path: str, *, exposure_s: float) -> None:
        if self._run is subprocess.run and shutil.which(self.executable) is None:
            raise CameraError(
                f"'{self.executable}' not found: install gphoto2 (e.g. apt-get install gphoto2) "
                "or use --camera simulated"
            )
        try:
            r = self._run(
                self.command(path, exposure_s), capture_output=True, text=True, timeout=self.timeout
            )
        except subprocess.TimeoutExpired:
            raise CameraError(f"gphoto2: no image after {self.timeout:g} s") from None
        if r.returncode != 0 or not os.path.isfile(path):
            msg = (r.stderr or r.stdout or "").strip().splitlines()
            raise CameraError(
                f"gphoto2 failed (exit {r.returncode}): {msg[-1] if msg else 'no output'}"
            )


class SimulatedCamera:
    """Renders the synthetic scene at the rig's current state.

    **Arguments:** `scene` a :class:`~silkjax.io.synthetic.SyntheticScene`; `state` a callable
    returning ``(target, shot, light, view, key)``: what the camera looks at (``"sample"``,
    ``"white"``, ``"chart"``, ``"ball"``, ``"dark"``), the filter's state, the light and view
    unit vectors the arms make (sample frame), and the frame's name (seeds its noise).
    """

    def __init__(self, scene, state: Callable[[], tuple]):
        self.scene, self.state = scene, state
        self.captures = 0

    def capture(self, path: str, *, exposure_s: float) -> None:
        from silkjax.io.images import write_image

        if os.path.splitext(path)[1].lower() not in (".tif", ".tiff", ".png"):
            raise CameraError(
                f"{path}: the simulated camera writes 16-bit TIFF or PNG frames, not "
                f"{os.path.splitext(path)[1] or 'no extension'}; set the plan's [camera] format "
                "= 'tif' to simulate it"
            )
        target, shot, light, view, key = self.state()
        raw = self.scene.frame(target, shot, light, view, key, exposure_s=exposure_s)
        write_image(path, raw, bits=16, force=True)
        self.captures += 1
