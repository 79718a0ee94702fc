"""Pictures of the mechanism, drawn with Pillow (no pygame): crank, slider on its rail,
the rod with its deflection exaggerated, the piezo patch coloured by the voltage, and
readouts of time, crank speed, mid-span deflection, torque and voltage.

``render_mode="human"`` shows the frames in a matplotlib window (imported lazily); with
a non-interactive backend (``MPLBACKEND=Agg``, headless) it draws off screen and never
blocks or fails.
"""

from __future__ import annotations

import math

import numpy as np

from ..physics import SliderCrankModel

#: Drawn deflection per real deflection.
EXAGGERATION = 3.0
FRAME_SIZE = (600, 360)
_BACKGROUND = (250, 250, 247)
_NON_INTERACTIVE = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}


def rod_points(model: SliderCrankModel, y: np.ndarray, exaggeration: float = 1.0,
               n_points: int = 61) -> tuple[np.ndarray, np.ndarray]:
    """(points (n_points, 2) [m], x (n_points,) [m]): the deflected rod centre line
    R(x) = A + x e1 + w(x) e2 (docs/model.md §3), with w scaled by ``exaggeration``."""
    p = model.params
    xi = np.asarray(y, dtype=np.float64)[:p.n_modes + 1]
    theta = xi[0]
    s_psi = p.lam * math.sin(theta)
    c_psi = math.sqrt(1.0 - s_psi * s_psi)
    x = np.linspace(0.0, p.l, n_points)
    w = model.deflection(xi, x) * exaggeration
    ax, ay = p.r * math.cos(theta), p.r * math.sin(theta)
    pts = np.stack([ax + x * c_psi + w * s_psi, ay - x * s_psi + w * c_psi], axis=1)
    return pts, x


def render_frame(model: SliderCrankModel, y, *, torque: float = 0.0, voltage: float = 0.0, t: float = 0.0,
                 omega_ref: float | None = None, exaggeration: float = EXAGGERATION,
                 size: tuple[int, int] = FRAME_SIZE) -> np.ndarray:
    """An RGB frame (H, W, 3) uint8 of the mechanism in state ``y`` (SI,
    ``[theta, q, theta_dot, q_dot]``)."""
    from PIL import Image, ImageDraw

    p = model.params
    y = np.asarray(y, dtype=np.float64)
    N = p.n_modes + 1
    width, height = size
    img = Image.new("RGB", (width, height), _BACKGROUND)
    draw = ImageDraw.Draw(img)
    scale = 0.86 * width / (p.l + 2.0 * p.r)
    ox, oy = 0.07 * width + p.r * scale, 0.58 * height

    def px(pts):
        pts = np.atleast_2d(pts)
        return [(float(ox + a * scale), float(oy - b * scale)) for a, b in pts]

    # rail and slider
    x_b = float(model.slider_position(y[:N]))
    draw.line(px([[p.l - p.r - 0.04, -0.012], [p.l + p.r + 0.04, -0.012]]), fill=(120, 120, 120), width=2)
    half_w, half_h = 0.028 * scale, 0.012 * scale
    (cx, cy), = px([[x_b, 0.0]])
    draw.rectangle([cx - half_w, cy - half_h, cx + half_w, cy + half_h], fill=(90, 110, 140), outline=(40, 40, 40))
    # rod with the piezo patch
    pts, x = rod_points(model, y, exaggeration)
    patch = (x >= p.x1) & (x <= p.x2)
    level = max(-1.0, min(1.0, voltage / p.voltage_limit))
    patch_colour = (230, int(180 - 120 * abs(level)), 60) if level >= 0 else (60, int(180 - 120 * abs(level)), 230)
    draw.line(px(pts[patch]), fill=patch_colour, width=9, joint="curve")
    draw.line(px(pts), fill=(50, 50, 50), width=3, joint="curve")
    # crank and pivots
    a = [p.r * math.cos(y[0]), p.r * math.sin(y[0])]
    draw.line(px([[0.0, 0.0], a]), fill=(160, 40, 40), width=7)
    for point, rad in (([0.0, 0.0], 6), (a, 4), ([x_b, 0.0], 4)):
        (qx, qy), = px([point])
        draw.ellipse([qx - rad, qy - rad, qx + rad, qy + rad], fill=(30, 30, 30))
    # readouts
    w_mid = float(model.midspan_deflection(y[:N]))
    speed = f"crank speed {y[N]:6.2f} rad/s" + ("" if omega_ref is None else f" (ref {omega_ref:.2f})")
    lines = [f"t = {t:5.2f} s   {speed}",
             f"w(l/2) = {w_mid * 1e3:+6.1f} mm   (deflection drawn x{exaggeration:g})",
             f"torque {torque:+6.2f} N m   voltage {voltage:+6.0f} V"]
    for i, text in enumerate(lines):
        draw.text((10, 8 + 16 * i), text, fill=(20, 20, 20))
    return np.asarray(img, dtype=np.uint8)


def frame_of_core(core, b: int = 0, **kwargs) -> np.ndarray:
    """Frame of env ``b`` of a :class:`~slidercrank_env.envs.core.BatchCore`."""
    table, r = core.table, core.rows
    model = core.model if not core.randomize else SliderCrankModel(core.episode_params(b))
    return render_frame(model, table[:r.torque, b], torque=float(table[r.torque, b]),
                        voltage=float(table[r.voltage, b]), t=float(table[r.t, b]),
                        omega_ref=float(table[r.omega_ref, b]), **kwargs)


class HumanViewer:
    """A matplotlib window showing frames; off screen (no error) on a non-interactive backend."""

    def __init__(self, title: str = "slider-crank", fps: float = 100.0):
        import matplotlib
        import matplotlib.pyplot as plt

        self._plt = plt
        self.interactive = matplotlib.get_backend().lower() not in _NON_INTERACTIVE
        self.fig, self.ax = plt.subplots(figsize=(6.0, 3.2))
        self.ax.set_axis_off()
        self.fig.subplots_adjust(0, 0, 1, 1)
        manager = getattr(self.fig.canvas, "manager", None)
        if manager is not None:
            manager.set_window_title(title)
        self.pause = 1.0 / fps
        self.image = None

    def show(self, frame: np.ndarray) -> None:
        if self.image is None:
            self.image = self.ax.imshow(frame)
        else:
            self.image.set_data(frame)
        if self.interactive:
            self._plt.pause(self.pause)
        else:
            self.fig.canvas.draw()

    def close(self) -> None:
        self._plt.close(self.fig)
