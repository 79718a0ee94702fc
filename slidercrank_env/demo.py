"""``slidercrank demo``: the open-loop mechanism under a constant motor torque.

Simulates the paper preset from rest with the fast RK4 path, checks it against the DOP853
reference, prints a table of the mid-span deflection and saves a plot.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .physics import SliderCrankModel, SliderCrankParams, reference_solve, simulate_rk4


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--torque", type=float, default=0.1, help="constant motor torque [N m] (default 0.1)")
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated time [s] (default 5)")
    parser.add_argument("--n-modes", type=int, default=1, help="number of rod modes (default 1)")
    parser.add_argument("--preset", choices=["paper", "steel_strip"], default="paper")
    parser.add_argument("--out", type=Path, default=Path("demo"), help="folder for demo.png (default ./demo)")


def simulate(params: SliderCrankParams, torque: float, seconds: float, dt: float = 1e-3):
    model = SliderCrankModel(params)
    y0 = np.zeros(2 * model.n_dof)
    t, y = simulate_rk4(model, y0, seconds, dt, torque=torque)
    ref = reference_solve(model, y0, (0.0, seconds), torque=torque, t_eval=t, rtol=1e-10, atol=1e-12)
    return model, t, y, ref.y.T


def run(args: argparse.Namespace) -> int:
    params = SliderCrankParams.from_dict({"preset": args.preset, "n_modes": args.n_modes})
    model, t, y, y_ref = simulate(params, args.torque, args.seconds)
    N = model.n_dof
    w_mid = model.midspan_deflection(y[:, :N])
    w_ref = model.midspan_deflection(y_ref[:, :N])
    print(f"{args.preset} preset, n = {args.n_modes}, omega_1 = {params.omega_1:.3f} rad/s, "
          f"constant torque {args.torque} N m from rest\n")
    print(f"{'t [s]':>6} {'theta [rad]':>12} {'theta_dot [rad/s]':>18} {'w(l/2) [mm]':>12}")
    for k in np.linspace(0, len(t) - 1, 11).astype(int):
        print(f"{t[k]:6.2f} {y[k, 0]:12.3f} {y[k, N]:18.3f} {1e3 * w_mid[k]:12.3f}")
    print(f"\npeak |w(l/2)| = {1e3 * np.max(np.abs(w_mid)):.3f} mm; RK4 (1 ms) vs DOP853 max difference "
          f"{1e3 * np.max(np.abs(w_mid - w_ref)):.2e} mm")
    path = _plot(t, y, w_mid, N, args)
    print(f"plot: {path}")
    return 0


def _plot(t, y, w_mid, N, args) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax1.plot(t, 1e3 * w_mid)
    ax1.set_ylabel("mid-span deflection w(l/2) [mm]")
    ax1.set_title(f"Open loop, constant torque {args.torque} N m ({args.preset}, n = {args.n_modes})")
    ax2.plot(t, y[:, N])
    ax2.set_ylabel("crank speed [rad/s]")
    ax2.set_xlabel("time [s]")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "demo.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
