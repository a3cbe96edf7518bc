#!/usr/bin/env python3
"""Reference solve of the MPC's OCP with CasADi + IPOPT, timed next to `ac3 solve`.

Issue 3 asks for the RTI feedback step to be at least 100x faster (p50) than "a CasADi+IPOPT
solve of the same OCP". This script rebuilds that OCP from the `problem` object that
`ac3 solve --json` prints (which echoes every parameter of the OCP for exactly this purpose),
solves it with IPOPT through CasADi the way a CasADi user writes an NMPC (multiple shooting,
exact Hessian, MUMPS), times K solves and compares the optimum with ac3's own `solution`.

The OCP (docs/mpc.md, src/mpc/ocp.rs, src/vehicle/):

    state x = [s_x, s_y, yaw, delta, v, a_rl], input u = [a_mpc, omega]
    beta = atan(L_r/L tan delta);  s_x' = v cos(yaw + beta);  s_y' = v sin(yaw + beta)
    yaw' = v/L tan beta;  delta' = omega;  v' = a_gain (a_mpc - a_rl);  a_rl' = lambda
    x_{i+1} = F(x_i, u_i, lambda): explicit RK4, `substeps` sub-intervals per Ts, u and lambda held
    min  sum_{i<N} |x_i - chi_i|^2_Q + |u_i - mu_i|^2_R + |x_N - chi_N|^2_P + rho sum_k sigma_k
    s.t. x_0 = x0, a_mpc and omega bounds (hard), and per stage k = 1..N one slack sigma_k >= 0:
         v_min - v_k <= sigma_k, delta_k - hi <= sigma_k, lo - delta_k <= sigma_k,
         a_l,k - hi <= sigma_k, lo - a_l,k <= sigma_k  with a_l = v^2 tan(delta) / L.

Usage (see docs/mpc.md, "Reference: CasADi + IPOPT on the same OCP"):

    ac3 solve --problem P.json --json | python3 benches/casadi_ipopt.py --repeat 200
    python3 benches/casadi_ipopt.py --ac3 target/release/ac3 --problem configs/problems/example.json
    ac3 solve --problem P.json --json | python3 benches/casadi_ipopt.py --self-test

Exit codes: 0 done (or self-test passed), 1 a solve failed or the self-test failed, 2 bad input.
Dependencies: the standard library and casadi (`pip install casadi==3.8.2`, which brings numpy;
the wheel bundles IPOPT and MUMPS).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Any, Sequence

PROG = "casadi_ipopt.py"

NX = 6
NU = 2
SX_, SY_, YAW, DELTA, V, A_RL = range(NX)
A_MPC, OMEGA = range(NU)

# Rows of the soft constraints per stage k = 1..N (the slack's own `sigma_k >= 0` is a variable
# bound here, a row in ac3's QP).
SOFT_ROWS = 5

# The self-test's tolerance on the rollout of ac3's inputs against ac3's states (m, rad, m/s):
# an SQP solution converged to a step of 1e-8 satisfies its nonlinear dynamics to far better
# than this, so a larger difference means the script's model is not ac3's.
SELF_TEST_STATE_TOL = 1e-9


class InputError(Exception):
    """Bad input: the message names the file and the field."""


class SolveError(Exception):
    """A solve (IPOPT or `ac3 solve`) did not succeed."""


# ---------------------------------------------------------------------------------------------
# Input: the JSON of `ac3 solve --json`
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Bounds:
    """The OCP's bounds, SI units (a_mpc is a unit command)."""

    a_mpc: tuple[float, float]
    omega_radps: tuple[float, float]
    delta_rad: tuple[float, float]
    lat_accel_mps2: tuple[float, float]
    v_min_mps: float


@dataclass(frozen=True)
class Problem:
    """Every parameter of one OCP, as `ac3 solve` echoed it (x0 and lambda already effective:
    the vanilla OCP's a_rl[0] and lambda are echoed as 0)."""

    ocp: str
    mode: str
    horizon: int
    ts_s: float
    substeps: int
    wheelbase_m: float
    rear_axle_to_cg_m: float
    accel_gain: float
    q: tuple[float, ...]
    r: tuple[float, ...]
    p: tuple[float, ...]
    slack_penalty: float
    bounds: Bounds
    x0: tuple[float, ...]
    lambda_per_s: float
    x_ref: tuple[tuple[float, ...], ...]
    u_ref: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class Ac3Solution:
    """ac3's solution of the same OCP (the `solution` object)."""

    status: str
    cost: float
    x: tuple[tuple[float, ...], ...]
    u: tuple[tuple[float, ...], ...]
    iterations: int
    max_slack: float


@dataclass(frozen=True)
class Ac3Output:
    """One `ac3 solve --json` output: the problem, ac3's solution and, with `--repeat`, its
    solve-time percentiles (µs)."""

    problem: Problem
    solution: Ac3Solution | None
    solve_us: dict[str, float] | None


class Reader:
    """Typed access to a JSON object that names the failing field in every error."""

    def __init__(self, label: str) -> None:
        self.label = label

    def fail(self, field: str, rule: str) -> InputError:
        return InputError(f"{self.label}: {field} {rule}")

    def get(self, obj: dict[str, Any], key: str, field: str) -> Any:
        if not isinstance(obj, dict):
            raise self.fail(field.rsplit(".", 1)[0], "must be an object")
        if key not in obj:
            raise self.fail(field, "is missing")
        return obj[key]

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(field, f"= {json.dumps(value)} must be a number")
        if not math.isfinite(value):
            raise self.fail(field, "must be finite")
        return float(value)

    def positive(self, value: Any, field: str) -> float:
        x = self.number(value, field)
        if x <= 0.0:
            raise self.fail(field, f"= {x} must be > 0")
        return x

    def integer(self, value: Any, field: str, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(field, f"= {json.dumps(value)} must be an integer")
        if not lo <= value <= hi:
            raise self.fail(field, f"= {value} is out of range: must be in [{lo}, {hi}]")
        return value

    def vector(self, value: Any, field: str, n: int, non_negative: bool = False) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(field, f"must be a list of {n} numbers")
        out = tuple(self.number(v, f"{field}[{i}]") for i, v in enumerate(value))
        if non_negative:
            for i, v in enumerate(out):
                if v < 0.0:
                    raise self.fail(f"{field}[{i}]", f"= {v} must be >= 0")
        return out

    def interval(self, value: Any, field: str) -> tuple[float, float]:
        lo, hi = self.vector(value, field, 2)
        if lo > hi:
            raise self.fail(field, f"= [{lo}, {hi}] must be ordered (lo <= hi)")
        return lo, hi

    def matrix(self, value: Any, field: str, rows: int, cols: int) -> tuple[tuple[float, ...], ...]:
        if not isinstance(value, list) or len(value) != rows:
            raise self.fail(field, f"must be {rows} rows of {cols} numbers")
        return tuple(self.vector(row, f"{field}[{i}]", cols) for i, row in enumerate(value))


def parse_output(text: str, label: str) -> Ac3Output:
    """Parses the JSON of `ac3 solve --json` (the `solution` object is optional: a problem
    echo alone can be solved, but not compared)."""
    rd = Reader(label)
    try:
        top = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{label}: not valid JSON: {e}") from None
    if not isinstance(top, dict):
        raise InputError(f"{label}: must be a JSON object (the output of `ac3 solve --json`)")
    pr = rd.get(top, "problem", "problem")
    g = lambda key: rd.get(pr, key, f"problem.{key}")  # noqa: E731
    ocp = g("ocp")
    if ocp not in ("cooperative", "vanilla"):
        raise rd.fail("problem.ocp", f'= {json.dumps(ocp)} must be "cooperative" or "vanilla"')
    mode = g("mode")
    if mode not in ("rti", "sqp"):
        raise rd.fail("problem.mode", f'= {json.dumps(mode)} must be "rti" or "sqp"')
    n = rd.integer(g("horizon"), "problem.horizon", 1, 200)
    b = g("bounds")
    gb = lambda key: rd.get(b, key, f"problem.bounds.{key}")  # noqa: E731
    bounds = Bounds(
        a_mpc=rd.interval(gb("a_mpc"), "problem.bounds.a_mpc"),
        omega_radps=rd.interval(gb("omega"), "problem.bounds.omega"),
        delta_rad=rd.interval(gb("delta"), "problem.bounds.delta"),
        lat_accel_mps2=rd.interval(gb("lat_accel"), "problem.bounds.lat_accel"),
        v_min_mps=rd.number(gb("v_min"), "problem.bounds.v_min"),
    )
    wheelbase = rd.positive(g("wheelbase_m"), "problem.wheelbase_m")
    rear = rd.positive(g("rear_axle_to_cg_m"), "problem.rear_axle_to_cg_m")
    if rear > wheelbase:
        raise rd.fail("problem.rear_axle_to_cg_m", f"= {rear} must be <= wheelbase_m ({wheelbase})")
    problem = Problem(
        ocp=ocp,
        mode=mode,
        horizon=n,
        ts_s=rd.positive(g("ts_s"), "problem.ts_s"),
        substeps=rd.integer(g("substeps"), "problem.substeps", 1, 1000),
        wheelbase_m=wheelbase,
        rear_axle_to_cg_m=rear,
        accel_gain=rd.positive(g("accel_gain"), "problem.accel_gain"),
        q=rd.vector(g("q"), "problem.q", NX, non_negative=True),
        r=rd.vector(g("r"), "problem.r", NU, non_negative=True),
        p=rd.vector(g("p"), "problem.p", NX, non_negative=True),
        slack_penalty=rd.positive(g("slack_penalty"), "problem.slack_penalty"),
        bounds=bounds,
        x0=rd.vector(g("x0"), "problem.x0", NX),
        lambda_per_s=rd.number(g("lambda"), "problem.lambda"),
        x_ref=rd.matrix(g("x_ref"), "problem.x_ref", n + 1, NX),
        u_ref=rd.matrix(g("u_ref"), "problem.u_ref", n, NU),
    )
    solution = None
    if "solution" in top:
        so = top["solution"]
        gs = lambda key: rd.get(so, key, f"solution.{key}")  # noqa: E731
        status = gs("status")
        if not isinstance(status, str):
            raise rd.fail("solution.status", "must be a string")
        solution = Ac3Solution(
            status=status,
            cost=rd.number(gs("cost"), "solution.cost"),
            x=rd.matrix(gs("x"), "solution.x", n + 1, NX),
            u=rd.matrix(gs("u"), "solution.u", n, NU),
            iterations=rd.integer(gs("iterations"), "solution.iterations", 0, 10**9),
            max_slack=rd.number(gs("max_slack"), "solution.max_slack"),
        )
    solve_us = None
    if "solve_us" in top:
        su = top["solve_us"]
        solve_us = {
            k: rd.number(rd.get(su, k, f"solve_us.{k}"), f"solve_us.{k}") for k in ("p50", "p99", "max")
        }
        solve_us["repeat"] = rd.integer(rd.get(su, "repeat", "solve_us.repeat"), "solve_us.repeat", 1, 10**9)
    return Ac3Output(problem=problem, solution=solution, solve_us=solve_us)


# ---------------------------------------------------------------------------------------------
# The OCP in CasADi
# ---------------------------------------------------------------------------------------------


def import_casadi() -> Any:
    """Imports casadi with an actionable message, so the usage errors above need no casadi.

    The bundled OpenBLAS (behind MUMPS) is limited to one thread unless the caller set
    OPENBLAS_NUM_THREADS / OMP_NUM_THREADS: ac3's MPC solves on one thread, so one thread each
    is the like-for-like comparison, and on a small shared machine extra BLAS threads only
    compete with the rest of the work. It must be set before the library loads."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import casadi  # noqa: PLC0415
    except ImportError:
        raise SolveError("casadi is not installed: pip install casadi==3.8.2") from None
    return casadi


def rk4_function(ca: Any, pr: Problem) -> Any:
    """F(x, u, lambda) as a CasADi SX function: the same f_a and RK4 as src/vehicle (u and
    lambda held over Ts, `substeps` equal sub-intervals)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    lam = ca.SX.sym("lambda")
    wheelbase = pr.wheelbase_m
    ratio = pr.rear_axle_to_cg_m / pr.wheelbase_m

    def f(s: Any) -> Any:
        tan_d = ca.tan(s[DELTA])
        beta = ca.atan(ratio * tan_d)
        heading = s[YAW] + beta
        v = s[V]
        return ca.vertcat(
            v * ca.cos(heading),
            v * ca.sin(heading),
            v / wheelbase * (ratio * tan_d),
            u[OMEGA],
            pr.accel_gain * (u[A_MPC] - s[A_RL]),
            lam,
        )

    h = pr.ts_s / pr.substeps
    s = x
    for _ in range(pr.substeps):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        s = s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ca.Function("F", [x, u, lam], [s], ["x", "u", "lambda"], ["next"])


@dataclass
class Nlp:
    """The multiple-shooting NLP, built once; x0, lambda and the references are parameters so
    one solver serves every solve of the same settings (as in an NMPC loop)."""

    solver: Any
    rk4: Any
    n_var: int
    lbx: list[float]
    ubx: list[float]
    lbg: list[float]
    ubg: list[float]
    build_s: float

    # Variable layout, the same as ac3's sparse QP (src/mpc/ocp.rs, Layout):
    # [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N, sigma_1 .. sigma_N].
    @staticmethod
    def x_index(i: int) -> int:
        return (NX + NU) * i

    @staticmethod
    def u_index(i: int) -> int:
        return (NX + NU) * i + NX

    @staticmethod
    def slack_index(n: int, k: int) -> int:
        return (NX + NU) * n + NX + (k - 1)


def parameter_vector(pr: Problem) -> list[float]:
    """[x0 (6), lambda, x_ref ((N+1)*6, row-major), u_ref (N*2)]: the NLP's parameter p."""
    out = list(pr.x0) + [pr.lambda_per_s]
    for row in pr.x_ref:
        out.extend(row)
    for row in pr.u_ref:
        out.extend(row)
    return out


def build_nlp(ca: Any, pr: Problem, symbolic: str, options: dict[str, Any]) -> Nlp:
    """Builds the NLP with `symbolic` = "sx" (every expression expanded into one SX graph) or
    "mx" (the RK4 function called per stage, what `casadi.Opti` builds) and an IPOPT solver."""
    started = time.perf_counter()
    n = pr.horizon
    sym = ca.SX if symbolic == "sx" else ca.MX
    big = math.inf
    rk4 = rk4_function(ca, pr)
    par = sym.sym("p", NX + 1 + (n + 1) * NX + n * NU)
    x0 = par[0:NX]
    lam = par[NX]
    ref_x = lambda i: par[NX + 1 + NX * i : NX + 1 + NX * (i + 1)]  # noqa: E731
    u_base = NX + 1 + (n + 1) * NX
    ref_u = lambda i: par[u_base + NU * i : u_base + NU * (i + 1)]  # noqa: E731

    xs = [sym.sym(f"x{i}", NX) for i in range(n + 1)]
    us = [sym.sym(f"u{i}", NU) for i in range(n)]
    sigma = sym.sym("sigma", n)
    parts: list[Any] = []
    lbx: list[float] = []
    ubx: list[float] = []
    for i in range(n + 1):
        parts.append(xs[i])
        lbx += [-big] * NX
        ubx += [big] * NX
        if i < n:
            parts.append(us[i])
            lbx += [pr.bounds.a_mpc[0], pr.bounds.omega_radps[0]]
            ubx += [pr.bounds.a_mpc[1], pr.bounds.omega_radps[1]]
    parts.append(sigma)
    lbx += [0.0] * n
    ubx += [big] * n
    w = ca.vertcat(*parts)

    q = ca.DM(pr.q)
    r = ca.DM(pr.r)
    p = ca.DM(pr.p)
    cost = 0
    for i in range(n):
        ex = xs[i] - ref_x(i)
        eu = us[i] - ref_u(i)
        cost += ca.dot(q, ex * ex) + ca.dot(r, eu * eu)
    ex = xs[n] - ref_x(n)
    cost += ca.dot(p, ex * ex) + pr.slack_penalty * ca.sum1(sigma)

    g: list[Any] = [xs[0] - x0]
    for i in range(n):
        g.append(xs[i + 1] - rk4(xs[i], us[i], lam))
    n_eq = NX * (n + 1)
    b = pr.bounds
    for k in range(1, n + 1):
        xk = xs[k]
        s = sigma[k - 1]
        lat = xk[V] * xk[V] * ca.tan(xk[DELTA]) / pr.wheelbase_m
        g.append(
            ca.vertcat(
                b.v_min_mps - xk[V] - s,
                xk[DELTA] - b.delta_rad[1] - s,
                b.delta_rad[0] - xk[DELTA] - s,
                lat - b.lat_accel_mps2[1] - s,
                b.lat_accel_mps2[0] - lat - s,
            )
        )
    lbg = [0.0] * n_eq + [-big] * (SOFT_ROWS * n)
    ubg = [0.0] * (n_eq + SOFT_ROWS * n)
    nlp = {"x": w, "p": par, "f": cost, "g": ca.vertcat(*g)}
    solver = ca.nlpsol("ocp", "ipopt", nlp, options)
    return Nlp(
        solver=solver,
        rk4=rk4,
        n_var=int(w.shape[0]),
        lbx=lbx,
        ubx=ubx,
        lbg=lbg,
        ubg=ubg,
        build_s=time.perf_counter() - started,
    )


def ipopt_options(warm_start: bool, tol: float | None, strict_bounds: bool, jit: bool) -> dict[str, Any]:
    """IPOPT as the issue specifies: exact Hessian, MUMPS, silent, default tolerances (tol 1e-8,
    acceptable_tol 1e-6) unless `tol` is given. The warm variant only adds
    `warm_start_init_point` so the given multipliers are used (IPOPT's warm-start bound pushes
    keep their defaults).

    `strict_bounds` sets `bound_relax_factor` 0: by default IPOPT relaxes every bound by 1e-8
    (relative, at least absolute 1e-8), so an active a_mpc <= 1 ends at 1 + 1e-8 and the cost
    drops by the bound's multiplier times 1e-8 (measured on the example problem: 7.7e-7 of
    cost, 4e-8 in u). ac3 keeps the bounds exactly; for an accuracy comparison below 1e-7
    use this.

    `jit` compiles the NLP's functions (objective, constraints, their derivatives and the
    Lagrangian Hessian) to C with gcc -O2 instead of running CasADi's virtual machine: the
    fastest CasADi setup for a fixed OCP, at a one-time compile cost (about 19 s here)."""
    opts: dict[str, Any] = {
        "print_time": False,
        "record_time": True,  # IPOPT's own t_wall_total in stats(), reported beside the call time
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.hessian_approximation": "exact",
        "ipopt.linear_solver": "mumps",
    }
    if warm_start:
        opts["ipopt.warm_start_init_point"] = "yes"
    if tol is not None:
        opts["ipopt.tol"] = tol
    if strict_bounds:
        opts["ipopt.bound_relax_factor"] = 0.0
    if jit:
        opts["jit"] = True
        opts["compiler"] = "shell"
        opts["jit_options"] = {"compiler": "gcc", "flags": ["-O2"], "verbose": False}
    return opts


def cold_guess(pr: Problem, nlp: Nlp) -> list[float]:
    """The initial guess ac3's `solve` starts from (Mpc::reset_guess): x0 held over the
    horizon, u_i = mu_i with a_mpc clipped to its bounds, zero slacks (IPOPT pushes them into
    the interior; ac3 starts at the minimal slack of the rollout, 0 unless a soft bound is
    violated)."""
    n = pr.horizon
    w = [0.0] * nlp.n_var
    for i in range(n + 1):
        w[nlp.x_index(i) : nlp.x_index(i) + NX] = list(pr.x0)
        if i < n:
            lo, hi = pr.bounds.a_mpc
            w[nlp.u_index(i)] = min(max(pr.u_ref[i][A_MPC], lo), hi)
            w[nlp.u_index(i) + 1] = 0.0
    return w


# ---------------------------------------------------------------------------------------------
# Cost as ac3 reports it, and the comparison
# ---------------------------------------------------------------------------------------------


def lateral_accel(pr: Problem, x: Sequence[float]) -> float:
    return x[V] * x[V] * math.tan(x[DELTA]) / pr.wheelbase_m


def minimal_slack(pr: Problem, x: Sequence[float]) -> float:
    """The largest soft-constraint violation of a state (Ocp::minimal_slack)."""
    b = pr.bounds
    al = lateral_accel(pr, x)
    return max(
        b.v_min_mps - x[V],
        x[DELTA] - b.delta_rad[1],
        b.delta_rad[0] - x[DELTA],
        al - b.lat_accel_mps2[1],
        b.lat_accel_mps2[0] - al,
        0.0,
    )


def reported_cost(pr: Problem, xs: Sequence[Sequence[float]], us: Sequence[Sequence[float]]) -> float:
    """J + rho sum_k max(violation_k, 0): the `cost` ac3 reports, evaluated on given plans so
    both solvers' plans are compared by the same formula (IPOPT's objective carries its
    interior-point slacks, which are not exactly the minimal ones)."""
    n = pr.horizon
    j = 0.0
    for i in range(n + 1):
        weights = pr.q if i < n else pr.p
        j += sum(weights[k] * (xs[i][k] - pr.x_ref[i][k]) ** 2 for k in range(NX))
        if i < n:
            j += sum(pr.r[k] * (us[i][k] - pr.u_ref[i][k]) ** 2 for k in range(NU))
    return j + pr.slack_penalty * sum(minimal_slack(pr, xs[k]) for k in range(1, n + 1))


def unpack(
    pr: Problem, nlp: Nlp, w: Sequence[float]
) -> tuple[list[list[float]], list[list[float]], list[float]]:
    n = pr.horizon
    xs = [list(w[nlp.x_index(i) : nlp.x_index(i) + NX]) for i in range(n + 1)]
    us = [list(w[nlp.u_index(i) : nlp.u_index(i) + NU]) for i in range(n)]
    slacks = [w[nlp.slack_index(n, k)] for k in range(1, n + 1)]
    return xs, us, slacks


def dynamics_defect(
    pr: Problem, rk4: Any, xs: Sequence[Sequence[float]], us: Sequence[Sequence[float]]
) -> float:
    """max |x_{i+1} - F(x_i, u_i, lambda)| and |x_0 - x0|: how far a plan is from satisfying the
    nonlinear dynamics (IPOPT stops once its scaled violation is below its tolerances)."""
    worst = max(abs(a - b) for a, b in zip(xs[0], pr.x0))
    for i in range(pr.horizon):
        nxt = rk4(xs[i], us[i], pr.lambda_per_s).full().ravel()
        worst = max(worst, max(abs(float(a) - b) for a, b in zip(nxt, xs[i + 1])))
    return worst


def max_abs_diff(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> float:
    return max(abs(x - y) for ra, rb in zip(a, b) for x, y in zip(ra, rb))


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------


def percentile(sorted_values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile (the smallest value with at least q of the samples at or below
    it), the convention of HdrHistogram's value_at_quantile that `ac3 solve` uses."""
    rank = max(1, math.ceil(q * len(sorted_values)))
    return sorted_values[rank - 1]


@dataclass
class Timed:
    """K solves of one variant: wall times around the solver call, IPOPT's own wall time,
    iteration counts and the first solve's result."""

    wall_ms: list[float]
    ipopt_ms: list[float]
    iterations: list[int]
    result: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        wall = sorted(self.wall_ms)
        ipopt = sorted(self.ipopt_ms)
        out: dict[str, Any] = {
            "repeat": len(wall),
            "solve_ms": {"p50": percentile(wall, 0.5), "p99": percentile(wall, 0.99), "max": wall[-1]},
            "iterations": self.iterations[0],
        }
        if min(self.iterations) != max(self.iterations):
            out["iterations_range"] = [min(self.iterations), max(self.iterations)]
        if ipopt:
            out["ipopt_wall_ms"] = {
                "p50": percentile(ipopt, 0.5),
                "p99": percentile(ipopt, 0.99),
                "max": ipopt[-1],
            }
        return out


def run_solves(nlp: Nlp, args: dict[str, Any], repeat: int) -> Timed:
    """Solves the identical problem `repeat` times from the identical start. The wall time is
    time.perf_counter around the solver call: what a CasADi user's control loop waits for,
    including CasADi's argument conversion; IPOPT's own `t_wall_total` is reported beside it."""
    wall: list[float] = []
    ipopt: list[float] = []
    iterations: list[int] = []
    first: dict[str, Any] | None = None
    for k in range(repeat):
        t0 = time.perf_counter()
        result = nlp.solver(**args)
        t1 = time.perf_counter()
        stats = nlp.solver.stats()
        if not stats.get("success", False):
            raise SolveError(f"IPOPT did not solve the OCP (solve {k + 1}): {stats.get('return_status')}")
        wall.append((t1 - t0) * 1e3)
        if "t_wall_total" in stats:
            ipopt.append(float(stats["t_wall_total"]) * 1e3)
        iterations.append(int(stats["iter_count"]))
        if first is None:
            first = {
                key: [float(v) for v in result[key].full().ravel()] for key in ("x", "f", "lam_x", "lam_g")
            }
            first["return_status"] = stats.get("return_status")
    assert first is not None
    return Timed(wall_ms=wall, ipopt_ms=ipopt, iterations=iterations, result=first)


# ---------------------------------------------------------------------------------------------
# ac3 itself (the one-command mode)
# ---------------------------------------------------------------------------------------------


def run_ac3(binary: str, problem_file: str, config_dir: str | None, mode: str, repeat: int) -> str:
    """Runs `ac3 solve --json --repeat K` on `problem_file` with its `mode` replaced (the mode
    is a field of the problem file, not a flag), sequentially, before IPOPT runs."""
    try:
        with open(problem_file, encoding="utf-8") as fh:
            spec = json.load(fh)
    except OSError as e:
        raise InputError(f"{problem_file}: cannot read: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{problem_file}: not valid JSON: {e}") from None
    if not isinstance(spec, dict):
        raise InputError(f"{problem_file}: must be a JSON object (an `ac3 solve` problem file)")
    spec["mode"] = mode
    with tempfile.NamedTemporaryFile("w", suffix=f"-{mode}.json", delete=False, encoding="utf-8") as tmp:
        json.dump(spec, tmp)
        path = tmp.name
    try:
        cmd = [binary, "solve", "--problem", path, "--json", "--repeat", str(repeat)]
        if config_dir is not None:
            cmd[2:2] = ["--config", config_dir]
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        except OSError as e:
            raise InputError(f"--ac3 {binary}: cannot run: {e.strerror}") from None
    finally:
        os.unlink(path)
    # ac3 names the temporary file; the user's file is the one to name.
    stderr = done.stderr.strip().replace(path, problem_file)
    if done.returncode == 2:
        raise InputError(stderr or f"`ac3 solve` rejected {problem_file}")
    if done.returncode != 0:
        raise SolveError(f"`ac3 solve` ({mode}) exited {done.returncode}: {stderr}")
    return done.stdout


# ---------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------


def self_test(ca: Any, out: Ac3Output) -> tuple[bool, list[str]]:
    """Checks that the script's model is ac3's: the rollout of ac3's inputs through the script's
    RK4 (the CasADi function the NLP uses) reproduces ac3's states to 1e-9, and the script's
    cost of ac3's plan equals ac3's reported cost. Needs a converged `sqp` solution: an RTI
    plan satisfies only the linearised dynamics."""
    pr, sol = out.problem, out.solution
    if sol is None:
        raise InputError("--self-test needs the `solution` of `ac3 solve --json`")
    if pr.mode != "sqp" or sol.status != "solved":
        raise InputError(
            f"--self-test needs a converged sqp solution (got mode {pr.mode!r}, status {sol.status!r}):"
            " an RTI plan satisfies only the linearised dynamics"
        )
    rk4 = rk4_function(ca, pr)
    step = lambda x, u: [float(v) for v in rk4(x, u, pr.lambda_per_s).full().ravel()]  # noqa: E731
    # Per interval (multiple shooting: each interval from ac3's own state) and as one rollout
    # from x0 (single shooting: the defects accumulate).
    defect = max(abs(a - b) for a, b in zip(sol.x[0], pr.x0))
    defect_stage = 0
    rollout = defect
    x = list(pr.x0)
    for i in range(pr.horizon):
        d = max(abs(a - b) for a, b in zip(step(list(sol.x[i]), sol.u[i]), sol.x[i + 1]))
        if d > defect:
            defect, defect_stage = d, i + 1
        x = step(x, sol.u[i])
        rollout = max(rollout, max(abs(a - b) for a, b in zip(x, sol.x[i + 1])))
    worst = max(defect, rollout)
    cost = reported_cost(pr, sol.x, sol.u)
    cost_rel = abs(cost - sol.cost) / max(1.0, abs(sol.cost))
    lines = [
        f"ac3's inputs through the script's RK4, per interval from ac3's states: max |x - x_ac3| = {defect:.3e}"
        f" (stage {defect_stage}); one rollout from x0: {rollout:.3e} (tolerance {SELF_TEST_STATE_TOL:.0e})",
        f"cost of ac3's plan by the script: {cost:.12f}, ac3 reports {sol.cost:.12f} (relative difference {cost_rel:.3e}; tolerance 1e-12)",
    ]
    ok = worst <= SELF_TEST_STATE_TOL and cost_rel <= 1e-12
    return ok, lines


def compare(
    ca: Any, out: Ac3Output, args: argparse.Namespace, ac3_rti_us: dict[str, float] | None
) -> dict[str, Any]:
    """Builds the solver(s), times the cold (and warm) solves and compares with ac3."""
    pr, sol = out.problem, out.solution
    cold_nlp = build_nlp(
        ca,
        pr,
        args.symbolic,
        ipopt_options(warm_start=False, tol=args.tol, strict_bounds=args.strict_bounds, jit=args.jit),
    )
    solve_args: dict[str, Any] = {
        "x0": cold_guess(pr, cold_nlp),
        "p": parameter_vector(pr),
        "lbx": cold_nlp.lbx,
        "ubx": cold_nlp.ubx,
        "lbg": cold_nlp.lbg,
        "ubg": cold_nlp.ubg,
    }
    cold = run_solves(cold_nlp, solve_args, args.repeat)
    xs, us, slacks = unpack(pr, cold_nlp, cold.result["x"])
    report: dict[str, Any] = {
        "ocp": pr.ocp,
        "horizon": pr.horizon,
        "symbolic": args.symbolic,
        "jit": args.jit,
        "strict_bounds": args.strict_bounds,
        "tol": args.tol,
        "variables": cold_nlp.n_var,
        "constraints": len(cold_nlp.lbg),
        "build_s": cold_nlp.build_s,
        "ipopt_status": cold.result["return_status"],
    }
    report.update(cold.summary())
    report["cost"] = reported_cost(pr, xs, us)
    report["ipopt_objective"] = cold.result["f"][0]
    # ac3's meaning of max_slack: the largest soft-constraint violation of the plan's states
    # (IPOPT's own slack variables end at about its barrier parameter, ~1e-8, not 0).
    report["max_slack"] = max(minimal_slack(pr, x) for x in xs[1:])
    report["max_slack_variable"] = max(slacks)
    report["max_dynamics_defect"] = dynamics_defect(pr, cold_nlp.rk4, xs, us)
    if sol is not None:
        report["ac3_mode"] = pr.mode
        report["ac3_status"] = sol.status
        report["cost_ac3"] = sol.cost
        report["cost_diff"] = report["cost"] - sol.cost
        report["max_u_diff"] = max_abs_diff(us, sol.u)
        report["max_x_diff"] = max_abs_diff(xs, sol.x)
    if args.warm:
        warm_nlp = build_nlp(
            ca,
            pr,
            args.symbolic,
            ipopt_options(warm_start=True, tol=args.tol, strict_bounds=args.strict_bounds, jit=args.jit),
        )
        warm_args = dict(solve_args)
        warm_args["x0"] = cold.result["x"]
        warm_args["lam_x0"] = cold.result["lam_x"]
        warm_args["lam_g0"] = cold.result["lam_g"]
        warm = run_solves(warm_nlp, warm_args, args.repeat)
        wx, wu, _ = unpack(pr, warm_nlp, warm.result["x"])
        report["warm"] = warm.summary()
        report["warm"]["max_u_diff_to_cold"] = max_abs_diff(wu, us)
    ac3_us: dict[str, dict[str, float]] = {}
    if out.solve_us is not None:
        report["ac3_solve_us"] = {"mode": pr.mode, **out.solve_us}
        ac3_us[pr.mode] = out.solve_us
    if ac3_rti_us is not None:
        report["ac3_rti_feedback_us"] = ac3_rti_us
        ac3_us["rti"] = ac3_rti_us
    variants = {"cold": report} | ({"warm": report["warm"]} if "warm" in report else {})
    ratios = {
        f"ipopt_{variant}_over_ac3_{mode}": v["solve_ms"]["p50"] * 1e3 / us_["p50"]
        for variant, v in variants.items()
        for mode, us_ in sorted(ac3_us.items())
    }
    if ratios:
        report["ratio_p50"] = ratios
    return report


def print_text(report: dict[str, Any]) -> None:
    """The human-readable summary."""

    def ms(d: dict[str, float]) -> str:
        return f"p50 {d['p50']:.3f}  p99 {d['p99']:.3f}  max {d['max']:.3f} ms"

    print(
        f"CasADi {report['casadi_version']} + IPOPT (MUMPS, exact Hessian), {report['symbolic'].upper()} graph"
        f"{', jit' if report['jit'] else ''}{', strict bounds' if report['strict_bounds'] else ''}"
        f"{'' if report['tol'] is None else ', tol %g' % report['tol']}, "
        f"{report['ocp']} OCP, N = {report['horizon']}: {report['variables']} variables, "
        f"{report['constraints']} constraints, built in {report['build_s']:.2f} s"
    )
    print(
        f"cold ({report['repeat']} solves from ac3's initial guess): {ms(report['solve_ms'])}, "
        f"{report['iterations']} IPOPT iterations ({report['ipopt_status']})"
    )
    if "ipopt_wall_ms" in report:
        print(f"  IPOPT's own t_wall_total: {ms(report['ipopt_wall_ms'])}")
    if "warm" in report:
        w = report["warm"]
        print(
            f"warm ({w['repeat']} solves from the cold solution and its multipliers): {ms(w['solve_ms'])}, "
            f"{w['iterations']} IPOPT iterations"
        )
    print(
        f"cost {report['cost']:.9f} (IPOPT objective {report['ipopt_objective']:.9f}, max slack {report['max_slack']:.2e}, "
        f"max dynamics defect {report['max_dynamics_defect']:.2e})"
    )
    if "cost_ac3" in report:
        print(
            f"vs ac3 ({report['ac3_mode']}, {report['ac3_status']}): cost_ac3 {report['cost_ac3']:.9f}, "
            f"cost diff {report['cost_diff']:.3e}, max |u - u_ac3| {report['max_u_diff']:.3e}, "
            f"max |x - x_ac3| {report['max_x_diff']:.3e}"
            + (
                "  (an RTI plan is one QP from ac3's initial guess, not the NLP optimum: use --mode sqp problems)"
                if report["ac3_mode"] == "rti"
                else ""
            )
        )
    if "ac3_solve_us" in report:
        a = report["ac3_solve_us"]
        print(
            f"ac3 {a['mode']} ({int(a['repeat'])} solves): p50 {a['p50']:.1f}  p99 {a['p99']:.1f}  max {a['max']:.1f} us"
        )
    if "ac3_rti_feedback_us" in report:
        a = report["ac3_rti_feedback_us"]
        print(
            f"ac3 rti feedback ({int(a['repeat'])} solves): p50 {a['p50']:.1f}  p99 {a['p99']:.1f}  max {a['max']:.1f} us"
        )
    for name, ratio in report.get("ratio_p50", {}).items():
        print(f"p50 ratio {name}: {ratio:.1f}")
    print("load average (1, 5, 15 min): " + ", ".join(f"{x:.2f}" for x in report["load_average"]))


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Solve the OCP echoed by `ac3 solve --json` with CasADi + IPOPT: timing and accuracy vs ac3.",
    )
    ap.add_argument("--input", metavar="FILE", help="the JSON of `ac3 solve --json` (default: stdin)")
    ap.add_argument(
        "--ac3",
        metavar="BIN",
        help="run BIN solve on --problem in sqp mode (accuracy, SQP timing) and rti mode (feedback timing) first",
    )
    ap.add_argument(
        "--problem", metavar="FILE", help="with --ac3: the `ac3 solve` problem file (its mode is overridden)"
    )
    ap.add_argument("--config", metavar="DIR", help="with --ac3: passed to `ac3 solve --config`")
    ap.add_argument("--repeat", type=int, default=200, metavar="K", help="solves per variant (default 200)")
    ap.add_argument(
        "--symbolic",
        choices=("sx", "mx"),
        default="sx",
        help="expression graph of the NLP (default sx, the faster)",
    )
    ap.add_argument("--tol", type=float, metavar="TOL", help="IPOPT's tol (default: IPOPT's default, 1e-8)")
    ap.add_argument(
        "--strict-bounds",
        action="store_true",
        help="IPOPT bound_relax_factor 0 (default: IPOPT's 1e-8 relaxation)",
    )
    ap.add_argument(
        "--jit",
        action="store_true",
        help="compile the NLP's functions with gcc -O2 (default: CasADi's virtual machine)",
    )
    ap.add_argument("--no-warm", dest="warm", action="store_false", help="skip the warm-started variant")
    ap.add_argument(
        "--self-test",
        action="store_true",
        help="only check that the script's RK4 and cost reproduce ac3's sqp solution",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat {args.repeat} must be >= 1")
    if args.tol is not None and not (math.isfinite(args.tol) and args.tol > 0.0):
        ap.error(f"--tol {args.tol} must be a positive number")
    if (args.ac3 is None) != (args.problem is None):
        ap.error("--ac3 and --problem go together")
    if args.ac3 is not None and args.input is not None:
        ap.error("--input and --ac3 exclude each other")
    if args.config is not None and args.ac3 is None:
        ap.error("--config needs --ac3")
    return args


def main(argv: Sequence[str]) -> int:
    args = parse_args(argv)
    try:
        ac3_rti_us = None
        if args.ac3 is not None:
            sqp_repeat = 1 if args.self_test else args.repeat
            sqp_text = run_ac3(args.ac3, args.problem, args.config, "sqp", sqp_repeat)
            out = parse_output(sqp_text, f"`ac3 solve` on {args.problem}")
            if not args.self_test:
                rti = parse_output(
                    run_ac3(args.ac3, args.problem, args.config, "rti", args.repeat),
                    f"`ac3 solve` on {args.problem}",
                )
                ac3_rti_us = rti.solve_us
        elif args.input is not None:
            try:
                with open(args.input, encoding="utf-8") as fh:
                    text = fh.read()
            except OSError as e:
                raise InputError(f"{args.input}: cannot read: {e.strerror}") from None
            out = parse_output(text, args.input)
        else:
            out = parse_output(sys.stdin.read(), "<stdin>")
        ca = import_casadi()
        if args.self_test:
            ok, lines = self_test(ca, out)
            for line in lines:
                print(line)
            print("self-test " + ("passed" if ok else "FAILED"))
            return 0 if ok else 1
        report = compare(ca, out, args, ac3_rti_us)
        report["casadi_version"] = ca.__version__
        report["load_average"] = list(os.getloadavg())
    except InputError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except SolveError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report, sort_keys=True))
    else:
        print_text(report)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
