"""`silkjax view MAPS`: the interactive real-time viewer (GLFW window, moderngl renderer).

Drag with the left button to move the light, with the right button to orbit the camera; keys:
``I`` next illuminant, ``S`` next display space, ``C`` flat sample / draped cloth, ``+``/``-``
drape amplitude, ``Q`` or Esc to quit. The window title shows the state and the frame rate.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

from silkjax_cli.common import CLIError

ILLUMINANTS = ("D65", "A", "D50", "F2", "F11", "LED-B3", "LED-V1")
SPACES = ("srgb", "display-p3")


@dataclass
class ViewerState:
    """What the viewer shows; changed by :meth:`drag` and :meth:`key` (no window needed)."""

    light: list[float] = field(default_factory=lambda: [35.0, 0.0])  # theta, phi in degrees
    view: list[float] = field(default_factory=lambda: [0.0, -90.0])
    illuminant: int = 0
    space: int = 0
    cloth: bool = False
    drape: float = 0.06
    running: bool = True

    def drag(self, dx: float, dy: float, *, right: bool = False) -> None:
        """Mouse motion in pixels while a button is held."""
        target = self.view if right else self.light
        target[1] = (target[1] + 0.5 * dx + 180.0) % 360.0 - 180.0
        target[0] = min(85.0, max(0.0, target[0] + 0.3 * dy))

    def key(self, name: str) -> None:
        name = name.upper()
        if name == "I":
            self.illuminant = (self.illuminant + 1) % len(ILLUMINANTS)
        elif name == "S":
            self.space = (self.space + 1) % len(SPACES)
        elif name == "C":
            self.cloth = not self.cloth
        elif name in ("+", "="):
            self.drape = min(0.3, self.drape + 0.02)
        elif name == "-":
            self.drape = max(0.0, self.drape - 0.02)
        elif name in ("Q", "ESCAPE"):
            self.running = False

    @staticmethod
    def direction(angles) -> tuple[float, float, float]:
        t, p = math.radians(angles[0]), math.radians(angles[1])
        return (math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t))

    def title(self, fps: float) -> str:
        mode = f"cloth (drape {self.drape:.2f})" if self.cloth else "flat"
        return (
            f"silkjax view - {ILLUMINANTS[self.illuminant]}, {SPACES[self.space]}, light "
            f"{self.light[0]:.0f}/{self.light[1]:.0f} deg, {mode} - {fps:.1f} fps"
        )


def _glfw_reason(caught: list[warnings.WarningMessage]) -> str:
    """GLFW's own error text from the warnings pyGLFW issued (e.g. "X11: The DISPLAY
    environment variable is missing")."""
    texts = []
    for w in caught:
        msg = w.message.args[0] if getattr(w.message, "args", None) else w.message
        if isinstance(msg, bytes):
            msg = msg.decode(errors="replace")
        msg = str(msg)
        if msg.startswith("(") and ") " in msg:  # "(65550) b'X11: ...'"
            msg = msg.split(") ", 1)[1]
        if msg.startswith(("b'", 'b"')):
            msg = msg[2:-1]
        texts.append(msg)
    return "; ".join(dict.fromkeys(texts))


def run(
    maps_dir: str,
    *,
    width: int | None = None,
    frames: int | None = None,
    screenshot: str | None = None,
    keys: str = "",
) -> int:
    """Open the viewer on a fit's maps. `frames` stops after that many frames, `screenshot`
    then writes the last frame as a PNG, `keys` are pressed at start (e.g. ``"CI"``): for
    recordings and automatic checks."""
    import glfw
    import jax.numpy as jnp
    import numpy as np

    from silkjax import datasets, photometric, render
    from silkjax.viewer import GPURenderer
    from silkjax_cli.cmd_render import read_render_maps

    m = read_render_maps(maps_dir)  # with the calibration: per-band highlights in colour
    note = render.tint_note(m)
    if note:
        print(f"silkjax view: {note}")
    H, W = m["normals"].shape[:2]
    scale = min(1.0, (width or 1024) / max(H, W))
    ww, wh = max(64, int(W * scale)), max(64, int(H * scale))
    with warnings.catch_warnings(record=True) as caught:  # GLFW's reason, not a warning
        warnings.simplefilter("always")
        started = glfw.init()
    if not started:
        raise CLIError(
            f"cannot open a window ({_glfw_reason(caught) or 'GLFW did not start'}): "
            "on a machine without a screen use `silkjax render` for images, or "
            "`xvfb-run silkjax view ... --frames N --screenshot FILE.png`"
        )
    try:
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            window = glfw.create_window(ww, wh, "silkjax view", None, None)
        if not window:
            raise CLIError(
                f"cannot open a window with OpenGL 3.3 ({_glfw_reason(caught) or 'no reason given'})"
                "; `silkjax render --gpu` renders without a window"
            )
        glfw.make_context_current(window)
        h = np.asarray(photometric.height_from_normals(jnp.asarray(m["normals"])))
        h = (h - h.min()) / H
        r = GPURenderer.from_maps(m, height=h, ctx="window")
        ctx = r.ctx
        state = ViewerState()
        for k in keys:
            state.key(k)
        cmfs = datasets.cmfs()
        t_start = time.perf_counter()
        last = {"pos": None, "t": t_start, "frames": 0, "fps": 0.0}

        def on_key(win, key, scancode, action, mods):
            if action == glfw.PRESS:
                name = (
                    "ESCAPE" if key == glfw.KEY_ESCAPE else (glfw.get_key_name(key, scancode) or "")
                )
                state.key(name)

        def on_move(win, x, y):
            left = glfw.get_mouse_button(win, glfw.MOUSE_BUTTON_LEFT) == glfw.PRESS
            right = glfw.get_mouse_button(win, glfw.MOUSE_BUTTON_RIGHT) == glfw.PRESS
            if last["pos"] is not None and (left or right):
                state.drag(x - last["pos"][0], y - last["pos"][1], right=right and not left)
            last["pos"] = (x, y)

        glfw.set_key_callback(window, on_key)
        glfw.set_cursor_pos_callback(window, on_move)
        while state.running and not glfw.window_should_close(window):
            E = datasets.illuminant(ILLUMINANTS[state.illuminant])
            view = state.direction(state.view) if state.cloth else (0.0, 0.0, 1.0)
            r.set_view(state.direction(state.light), view, E, cmfs, space=SPACES[state.space])
            fw, fh = glfw.get_framebuffer_size(window)
            ctx.screen.use()
            ctx.screen.clear(0.0, 0.0, 0.0, 1.0)
            if state.cloth:
                r.draw_mesh(ctx.screen, size=(fw, fh), drape=state.drape, height_scale=0.5)
            else:
                r.draw(ctx.screen, size=(fw, fh))
            if screenshot and frames is not None and last.get("total", 0) + 1 >= frames:
                from silkjax.io.images import write_image

                px = np.frombuffer(ctx.screen.read(components=3), np.uint8).reshape(fh, fw, 3)
                write_image(screenshot, px[::-1] / 255.0, force=True)
            glfw.swap_buffers(window)
            glfw.poll_events()
            last["frames"] += 1
            last["total"] = last.get("total", 0) + 1
            if frames is not None and last["total"] >= frames:
                break
            now = time.perf_counter()
            if now - last["t"] > 0.5:
                last["fps"] = last["frames"] / (now - last["t"])
                last["t"], last["frames"] = now, 0
                glfw.set_window_title(window, state.title(last["fps"]))
        n = last.get("total", 0)
        elapsed = time.perf_counter() - t_start
        # the title's rate is refreshed twice a second; a short run reports its own average
        fps = last["fps"] or (n / elapsed if elapsed > 0 else 0.0)
        print(f"{n} frames, last {state.title(fps)}")
        if screenshot and n >= (frames or 0):
            print(f"wrote {screenshot}")
        r.release()
    finally:
        glfw.terminate()
    return 0
