"""The feedrate stage's settings, declared once (issue 22; see :mod:`workbench.settings`).

:class:`LimitSettings`: the kinematic limits, the contour tolerance the measured error is judged
against and the LP's contour limit E_max (the seed's: 30 mm/s, 1 m/s², 0.15 mm, E_max 0.12 mm with
its 25 % safety factor, given explicitly where it is used). :class:`LoopSettings`: the closed loop's
planner, margin and comparison. The twin's are :class:`workbench.twin.settings.TwinSettings`
(its ``n_w`` is the loop's committed window). Units: mm, s; the step parameters' m/s² and m/s³ as
named.
"""

from __future__ import annotations

from workbench.settings import setting, settings

#: the comparison's methods, in the order they are reported
METHODS = ("conservative", "physics", "dt", "oracle")


@settings
class LimitSettings:
    """The limits every method is held to."""

    v_max_mm_s: float = setting(30.0, "feed limit", unit="mm/s", min=1e-3)
    a_max_m_s2: float = setting(1.0, "axis acceleration limit", unit="m/s²", min=1e-3)
    j_max_m_s3: float = setting(None, "axis jerk limit (none: no jerk rows)", kind="float", unit="m/s³", min=1e-3)
    path_jerk_m_s3: float = setting(None, "jerk limit along the path for the LP methods (default: the conservative profile's, A_max over its 20 ms jerk time: 50 m/s³ at 1 m/s², so every method runs under the same kinematic limits; inf: no such rows)", kind="float", unit="m/s³", min=1e-3, finite=False)
    jerk_time_s: float = setting(0.02, "the conservative profile's jerk time (its acceleration ramps)", unit="s", min=1e-4)
    tolerance_mm: float = setting(0.15, "contour tolerance the measured error is judged against (at least 1 µm, the reference machine's encoder count: below it no run can be judged)", unit="mm", min=0.001)
    e_max_mm: float = setting(None, "contour limit of the LP, at most the tolerance (inf or left out: the purely kinematic optimum)", kind="float", unit="mm", min=0.0, finite=False)


@settings
class LoopSettings:
    """The closed loop's settings: its planner (the window LP and its linearization), the contour margin and the comparison."""

    n_tail: int = setting(30, "horizon beyond the window (it ends at rest)", min=3)
    smoothing: float = setting(3.0, "LP cost of path jerk: a jerk of 50 m/s³ for one sample costs this many samples of travel at the feed limit (0: none; the solutions are then bang-bang)", min=0.0)
    lookahead: bool = setting(True, "plan one window ahead of the machine, so that the pre-compensation sees a committed window of its future (without: command bursts at corners)")
    margin: str = setting("adaptive", "DT and oracle: adaptive holds each window below the tolerance less the recent misses of the contour prediction (measured distance to the path minus the planned magnitude of ε̃), starting from the misses of the twin's validation on the pre-training cycle; fixed keeps e_max_mm (the seed's 25 % safety factor)", choices=("adaptive", "fixed"))
    margin_quantile: float = setting(1.0, "adaptive margin: the quantile of the misses over the windows it remembers (margin_windows) taken off the tolerance (1: the largest)", min=0.5, max=1.0)
    margin_windows: int = setting(20, "adaptive margin: the windows of misses it remembers", min=1)
    margin_guard: float = setting(0.11, "adaptive margin: the share of the tolerance kept free beyond the misses, for what one run's misses cannot show: how much the plan's largest contour error moves between runs that differ in their last bits (BLAS kernels, SIMD paths). The windows are held below tolerance x (1 - margin_guard) less the misses, and the priced band ends there; a run whose largest error comes this close to the tolerance is marginal. 0.11: the largest such spread measured, 16.6 µm of 0.15 mm (the DT-based plan on soft_machine, machining; benchmarks/results/bench_variation_comparisons_before.txt)", min=0.0, max=0.5)
    twin_lags: str = setting("validated", "DT and oracle: validated chooses each axis's n2 by the one-standard-error rule on the horizon-long prediction error over the second half of the pre-training cycle (among 1, 2, 3, 4, 6, 8, 12, 16); fixed uses n2", choices=("validated", "fixed"))
    lp: str = setting("spline", "the window LP's decision variable: spline, the path variable as cubic B-spline coefficients (every knot_spacing samples; every row still sampled at every sample); samples, one per sample (the issue-7 formulation, about 3x the solve time)", choices=("spline", "samples"))
    knot_spacing: int = setting(5, "lp = spline: samples between knots (5: 15 coefficients over the 60-sample horizon, half the conservative profile's 20 ms jerk time)", min=1, max=30)
    linearization: str = setting("warm", "where each window's LP is linearized: warm, first one solve over the whole horizon linearized where the plan will likely go (the previous plan's tail without its final braking, slowed for the path's turns and made reachable, approximately: WindowPlanner.ahead), and where its plan fails on the true path one more at that plan (a Newton step), then the same at the tail, the first that holds taken, else the sequence (about 1.2 solves per window on the butterfly); tail, the same at the previous plan's tail held at its end alone (about 1.7); cruise, the same at the entry speed held over the window and braking to rest in the tail (about 1.5); free, the same at the free run (accelerate over the window, brake in the tail); sequential, the sequence alone: a quick solve at the free run in a small trust region, then re-linearized at the plan until it settles (4-5.5 solves per window). Measured on four machines, three seeds: benchmarks/results/bench_dt_targets*.txt", choices=("warm", "tail", "cruise", "free", "sequential"))
    n_relin: int = setting(12, "the sequence's largest number of re-linearizations per window", min=1)
    deadline_ms: float = setting(None, "a real controller's time for each window's plan, from the window's start: past it the planner's sequence stops at its latest plan of its own that holds on the true path (the one-solve starts and the steps before a plan holds are not bounded: the tail alone would stall the machine at a corner; a solve started before it finishes). None: no deadline, so that runs do not depend on the machine's speed (offline runs, reports). The plan's commands, the twin's update and the margin come after it within the window", kind="float", unit="ms", min=1e-6)
    aim_below: float = setting(0.005, "the LP aims at the acceleration, jerk and contour limits less this fraction (and may use up to the limits plus 1 %)", min=0.0, max=0.5)
    contour_slack: float = setting(float("inf"), "the contour rows' slack bound as a fraction of E_max (inf: soft rows; their excess priced up to the tolerance, see contour_price, and an exact penalty beyond)", min=0.0, finite=False)
    contour_price: float = setting(10.0, "soft contour rows: a plan predicted over the window's contour limit by 1 % of E_max, on one sample, pays this many samples of travel at the feed limit, up to the tolerance (the room the adaptive margin keeps for the prediction's misses; with the fixed margin none: the seed's E_max keeps the exact penalty); beyond the tolerance the exact penalty. inf: the exact penalty from the limit on (the LP then gives any travel for the least excess, also one the past has committed, and the feed follows each window's prediction at the path-jerk limit). 10: the smallest of 1, 3, 10, 30 that met the DT targets (0 over, within 1.05 x the oracle) as often as inf on 24 runs, checked on 24 others (benchmarks/results/bench_dt_targets_price*.txt, _heldout*.txt)", min=0.0, finite=False)
    infeasible_windows: int = setting(10, "a plan predicted over 1.5 times the window's contour limit (plus its priced band up to the tolerance) this many windows in a row ends the run (brought to rest)", min=1)
    bisection_steps: int = setting(8, "conservative: bisection steps of the limits' scale", min=1, max=20)


@settings
class BoundSettings:
    """The purely kinematic time-optimal bound (``workbench.feedrate.bound``)."""

    intervals: int = setting(8000, "arc-length intervals of the grid (the bound changes by < 0.01 % from 4000 to 16000 on the butterfly)", min=10, max=200_000)


#: the conservative, curvature-limited feed of the butterfly example runs (``datasets/``, ``workbench
#: simulate butterfly``): half the seed's limits, tangential and centripetal (mm/s, mm/s²)
BUTTERFLY_EXAMPLE_FEED = {"v_max_mm_s": 15.0, "a_max_mm_s2": 500.0, "a_lat_mm_s2": 500.0}

#: the window LP's form (``LoopSettings.lp``) -> the solver of ``ClosedLoop`` that runs it, written once
#: (the same LP as a cvxpy model, ``lp.WindowLP``, is the LP tests' reference, not a form of the loop)
LP_SOLVER = {"spline": "spline", "samples": "highs"}

#: the product's limits (the seed's)
LIMITS = LimitSettings()
#: the product's time-optimal bound
BOUND = BoundSettings()
#: the product's closed loop
LOOP = LoopSettings()
