"""The seed paper's figures, in one place (issue 22): every report section and test reads them here.

From ``../shared/seed/000_d7ddd17deee37942.txt`` as ``../shared/DESIGN.md`` ("Numbers from the
paper to hold results against") lists them. Percentages are reductions or gains (%), times in s.
"""

from __future__ import annotations

#: §3.1 simulation: the internal model cuts the RMS prediction error of x by this much (%)
SEC31_IM_REDUCTION_PCT = 27.7
#: §3.3 experiments: the twin's cut of the prediction error per (axis, scenario) (%)
SEC33_TWIN_REDUCTION_PCT = {("x", "air"): 47.3, ("x", "machining"): 45.7, ("y", "air"): 4.0, ("y", "machining"): 34.6}
#: §3.3: the DT-based method finishes this much faster than the conservative one (%)
SEC33_DT_FASTER_PCT = {"air": 35.0, "machining": 17.2}
#: §3.3: the physics-based method violates the tolerance, the DT-based one meets it
SEC33_MEETS_TOLERANCE = {"physics": False, "dt": True}
#: §3.3: the whole machining trajectory is computed in this many seconds (on the seed's dSPACE board)
SEC33_COMPUTE_S_MACHINING = 2.04
