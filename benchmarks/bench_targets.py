"""The flight core's accuracy targets (issue 2), measured on the nonlinear plant.

Run: python benchmarks/bench_targets.py   (prints a Markdown table, ~1 minute)
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from flightctl.sim.flight import fly
from flightctl.params import load_setup
from flightctl.params import PARAMS_DIR

CONFIGS = (
    ("pd", "gains.yaml"),
    ("luukkonen-pd", "gains.yaml"),
    ("lqr", "gains.yaml"),
    ("se3", "gains.yaml"),
    ("pd", "gains_tracking.yaml"),
)
DIAGONAL = np.array([1.0, -1.0, 1.0]) / math.sqrt(3.0)


def row(controller: str, gains: str, tau_s: float) -> list[str]:
    setup = load_setup(gains_path=PARAMS_DIR / gains, overrides=[f"motor_time_constant_s={tau_s}"])
    circle = fly(controller, "circle", setup=setup).metrics()
    quintic = fly(controller, "circle", setup=setup, profile="quintic").metrics()
    diamond = fly(controller, "diamond", setup=setup).metrics()
    offset = fly(controller, "hover", setup=setup, start_offset_m=tuple(2.0 * DIAGONAL), duration_s=4.0)
    err_3s = offset.position_error_m[offset.t_s >= 3.0].max()
    step = fly(controller, "step", setup=setup)
    x = step.position_m[:, 0]
    outside = np.where(np.abs(x - 1.0) > 0.02)[0]
    settle = step.t_s[outside[-1]] - 1.0 if len(outside) else 0.0
    mm = lambda v: f"{v * 1000:.1f}"  # noqa: E731
    return [
        f"`{controller}`" + ("" if gains == "gains.yaml" else f" ({gains})"),
        f"{tau_s}",
        mm(circle["rmse_m"]),
        mm(quintic["rmse_m"]),
        mm(diamond["rmse_m"]),
        mm(err_3s),
        f"{settle:.2f}",
        f"{(x.max() - 1.0) * 100:.1f}",
    ]


def main() -> None:
    header = ["controller", "motor tau (s)", "circle constant RMSE (mm)", "circle quintic RMSE (mm)",
              "diamond RMSE (mm)", "2 m offset: max error after 3 s (mm)", "1 m step: 2 % settle (s)",
              "step overshoot (%)"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for tau in (0.072, 0.005):
        for controller, gains in CONFIGS:
            print("| " + " | ".join(row(controller, gains, tau)) + " |", flush=True)


if __name__ == "__main__":
    main()
