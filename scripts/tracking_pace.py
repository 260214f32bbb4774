#!/usr/bin/env python
"""How much of each commanded row the arm makes within its env step, from episode traces.

For every env step whose action row commands >= 4 mm (translation) or >= 0.02 rad (rotation) with
no contact (|F| < 2 N on every axis), the fraction of the row made by the next step: the motion
projected on the row over the row's length. Prints the 25/50/75th percentiles per trace:

    .venv/bin/python scripts/tracking_pace.py runs/X/traces/T1_baseline_0.npz runs/X/traces/T1_adaptor_0.npz

(ManiSkill T1 clean, seeds 0 and 3: pd_ee_delta_pose 38 % / 40 % of a translation / rotation row,
the adaptor before ManiSkill's reference mass and orientation_zeta 32 % / 21-28 %; docs/RESULTS.md.)
"""

from __future__ import annotations

import sys

import numpy as np

from compliantvla.formats import POSITION_SCALE_M, ROTATION_SCALE_RAD
from compliantvla.rotations import orientation_error, rotvec_to_mat


def fractions(path: str) -> tuple[list[float], list[float]]:
    """(translation, rotation) fractions of the free-motion rows of one trace."""
    d = np.load(path, allow_pickle=True)
    act, pos, rv, w = d["action"], d["ee_pos_m"], d["ee_rotvec_rad"], d["wrench_n"]
    trans: list[float] = []
    rot: list[float] = []
    for i in range(len(act) - 1):
        if np.abs(w[i, :3]).max() >= 2.0:
            continue
        row = act[i, :3] * POSITION_SCALE_M
        n = float(np.linalg.norm(row))
        if n >= 0.004:
            trans.append(float((pos[i + 1] - pos[i]) @ row) / n**2)
        row_r = act[i, 3:6] * ROTATION_SCALE_RAD
        n_r = float(np.linalg.norm(row_r))
        if n_r >= 0.02:
            turned = orientation_error(rotvec_to_mat(rv[i + 1]), rotvec_to_mat(rv[i]))
            rot.append(float(turned @ row_r) / n_r**2)
    return trans, rot


def main(paths: list[str]) -> int:
    if not paths:
        print(__doc__)
        return 2
    for path in paths:
        trans, rot = fractions(path)
        cells = []
        for name, xs in (("translation", trans), ("rotation", rot)):
            q = np.percentile(xs, [25, 50, 75]) if xs else [np.nan] * 3
            cells.append(f"{name} {len(xs):3d} rows: {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f}")
        print(f"{path}: " + "; ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
