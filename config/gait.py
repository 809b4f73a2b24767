#!/usr/bin/env python3
"""Writes config/gait.csv, the reference file of config/gait-12.toml: a travelling-wave gait
for the stingray's twelve fins (docs/references.md).

Fin i (0 = the front) tracks

    z_i(t) = A(t) * g_i * sin(2*pi*f*t - i*lag)

- f = 0.4 Hz, and lag = 2*pi/12 between neighbouring fins: one wavelength along the twelve
  fins, the wave running from the front fin to the back;
- A(t): the amplitude ramps up smoothly from 0 to 60 mm over the first 1.5 s (a start from
  rest), holds, and eases down to 30 mm over the last 1.5 s (slowing down);
- g_i = 0.7 + 0.3 * i / 11: the back fins beat wider than the front ones, as a ray's do.

Every value stays within 60 mm (controller.max_abs_y_mm is 250). Rows every 0.05 s from 0 to
4 s (the run's duration); finstack interpolates linearly between them at 100 Hz. Values are
rounded to 1 µm.

Usage: python3 config/gait.py > config/gait.csv
"""

import math

FINS = 12
FREQ_HZ = 0.4
LAG_RAD = 2 * math.pi / FINS
PEAK_MM = 60.0
CRUISE_END_MM = 30.0
DURATION_S = 4.0
STEP_S = 0.05
RAMP_S = 1.5


def smooth(x):
    """0 at x <= 0, 1 at x >= 1, a cosine ease in between."""
    x = min(max(x, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * x)


def amplitude(t):
    up = PEAK_MM * smooth(t / RAMP_S)
    down = (PEAK_MM - CRUISE_END_MM) * smooth((t - (DURATION_S - RAMP_S)) / RAMP_S)
    return up - down


def main():
    print("# A travelling-wave gait for twelve fins, written by config/gait.py (see there).")
    print("t_s," + ",".join(f"fin_{i}" for i in range(FINS)))
    rows = round(DURATION_S / STEP_S)
    for n in range(rows + 1):
        t = n * STEP_S
        cells = [f"{t:.2f}"]
        for i in range(FINS):
            gain = 0.7 + 0.3 * i / (FINS - 1)
            z = amplitude(t) * gain * math.sin(2 * math.pi * FREQ_HZ * t - i * LAG_RAD)
            cells.append(f"{z:.3f}" if abs(z) >= 0.0005 else "0")
        print(",".join(cells))


if __name__ == "__main__":
    main()
