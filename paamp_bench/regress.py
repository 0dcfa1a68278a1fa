"""The regression guard: a candidate's records against a baseline's, matched on the key alone.

A key is flagged when its status, k or l changed, or when its median effective time
(t_solve if solved, else the time limit) divided by the run's calibration LP grew by
more than `factor` (a uniformly slower machine slows the calibration LP as much, so it
is not a regression). Sub-millisecond cells are all noise and only their numbers count.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .records import summarise

NOISE_FLOOR_MS = 1.0


def compare(baseline: pd.DataFrame, candidate: pd.DataFrame, factor: float) -> pd.DataFrame:
    """The problems found, one row each: key label, what, baseline value, candidate value."""
    b = summarise(baseline).set_index("key")
    c = summarise(candidate).set_index("key")
    problems = []

    def label(frame, key):
        r = frame.loc[key]
        opts = ",".join(f"{k}={v}" for k, v in sorted(r["variant"].items()))
        return f"s{r['system']}/{r['method']}" + (f"[{opts}]" if opts else "") + f" @{r['library_role']}" \
            + f" (limit {r['time_limit']:g} s)"

    for key in b.index.difference(c.index):
        problems.append({"cell": label(b, key), "what": "missing in candidate", "baseline": "", "candidate": ""})
    for key in b.index.intersection(c.index):
        for col in ("status", "k_all", "l_all"):
            if b.at[key, col] != c.at[key, col]:
                problems.append({"cell": label(b, key), "what": f"{col.removesuffix('_all')} changed",
                                 "baseline": b.at[key, col], "candidate": c.at[key, col]})
        bt, ct = b.at[key, "t_norm"], c.at[key, "t_norm"]
        if np.isfinite(bt) and np.isfinite(ct) and ct > factor * max(bt, 1e-9) \
                and c.at[key, "t_eff_ms"] > NOISE_FLOOR_MS:
            problems.append({"cell": label(b, key), "what": f"t_solve x{ct / bt:.1f} (normalised) > x{factor:g}",
                             "baseline": f"{b.at[key, 't_eff_ms']:.3f} ms",
                             "candidate": f"{c.at[key, 't_eff_ms']:.3f} ms"})
    return pd.DataFrame(problems, columns=["cell", "what", "baseline", "candidate"])
