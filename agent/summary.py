"""Belief summaries: what robots exchange (docs/architecture.md, "What robots exchange"), as pure functions.

A summary is robot t's belief after one SVBP iteration: its particle trajectory positions `(M, T+1, 2)`, log phi_t
at each particle `(M,)`, log m_{u->t} at each particle for each of its neighbours u `(K, M)` with their ids `(K,)`,
the time of the first state `t0` (wall clock of the sender, seconds), `dt`, a sequence number and the robot id,
the ids of the robots its sender holds as standing (`held`; a restarted robot waits while it is among them), the
ids of the robots it chose as its neighbourhood (`chosen`; a robot among them takes the sender into its own), and
the trajectory it tracks (`plan` `(T+1, 2)`, its estimate: where it will drive, which in a crowd is often not its
particles' mean).

- `encode` / `decode`: summary <-> bridge message (a msgpack map; arrays travel as numpy arrays). `decode`
  validates everything and raises `SummaryError` naming what was expected and what arrived.
- `align`: resample a neighbour's positions onto the receiver's time grid (linear interpolation, holding the
  first state before t0 and the last state past the horizon, or extrapolating the last segment's velocity).
- `Track` / `decode_track`: a neighbour's tracked plan, its `plan` topic (`(T+1, 2)` positions from `t0`): small,
  and subscribed to every `comm.plan_period` (2 s) from every robot, so a robot knows where a far robot is
  (whose summaries come every `comm.far_period`, 1 s) when it dies.
- `neighbour_data`: stack aligned summaries into the planner's `NeighbourData`, picking in each summary the row
  of the message from the receiver (the divide-out that forms the "all but me" product).

No I/O, no asyncio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np

from agent.errors import SummaryError
from runtime.mpc import NeighbourData

KEYS = ("robot_id", "seq", "t0", "dt", "positions", "log_unary", "log_in", "neighbour_ids")


@dataclass(frozen=True)
class BeliefSummary:
    robot_id: int
    seq: int
    t0: float  # s, sender's wall clock at the first state
    dt: float  # s between states
    positions: np.ndarray  # M T+1 2, float32
    log_unary: np.ndarray  # M
    log_in: np.ndarray  # K M: log m_{u->t} at t's particles, row i from neighbour_ids[i]
    neighbour_ids: np.ndarray  # K, int64
    held: frozenset[int] = frozenset()  # the robots its sender holds as standing (also in its `plan` messages)
    stalled: bool = False  # its sender is stalled short of its goal (robots at their goals near it make way)
    chosen: frozenset[int] = frozenset()  # the robots its sender chose as its neighbourhood (its k nearest)
    plan: np.ndarray | None = None  # T+1 2, float32: the trajectory its sender tracks (None: a sender without it)

    @property
    def particles(self) -> int:
        return self.positions.shape[0]

    @property
    def horizon(self) -> int:
        return self.positions.shape[1] - 1

    @property
    def log_total(self) -> np.ndarray:
        """log phi_t + sum_u log m_{u->t}: `(M,)`."""
        return self.log_unary + self.log_in.sum(0)  # M

    @cached_property
    def mean_path(self) -> np.ndarray:
        """Mean particle trajectory: `(T+1, 2)` float64 (computed once per summary)."""
        return self.positions.mean(0, dtype=np.float64)

    @cached_property
    def path(self) -> np.ndarray:
        """Where the sender will drive: its tracked `plan`, or its mean particle trajectory when the summary has
        none: `(T+1, 2)` float64."""
        return self.mean_path if self.plan is None else self.plan.astype(np.float64)

    def path_at(self, times: np.ndarray) -> np.ndarray:
        """`path` at `times` (sender's clock), interpolated, held before the first and after the last state:
        `(n,) -> (n, 2)`; without a plan, the mean of `align`'s interpolation of the particles."""
        return interp_path(self.path, self.t0, self.dt, times)

    def position_now(self, t: float) -> np.ndarray:
        """`path` at time t (sender's clock): `(2,)`."""
        return self.path_at(np.array([t]))[0]


def interp_path(path: np.ndarray, t0: float, dt: float, times: np.ndarray) -> np.ndarray:
    """A path sampled at `t0 + j dt` (`(J, 2)`), linearly interpolated at `times` `(n,)`, its ends held: `(n, 2)`."""
    tau = (np.asarray(times, dtype=np.float64) - t0) / dt  # n: fractional state index (np.interp holds the ends)
    j = np.arange(path.shape[0])
    return np.stack([np.interp(tau, j, path[:, 0]), np.interp(tau, j, path[:, 1])], -1)


def encode(s: BeliefSummary) -> dict[str, Any]:
    """A summary as a bridge message (numpy arrays travel as dtype + shape + raw bytes)."""
    return {
        "robot_id": int(s.robot_id),
        "seq": int(s.seq),
        "t0": float(s.t0),
        "dt": float(s.dt),
        "positions": np.ascontiguousarray(s.positions, dtype=np.float32),
        "log_unary": np.ascontiguousarray(s.log_unary, dtype=np.float32),
        "log_in": np.ascontiguousarray(s.log_in, dtype=np.float32),
        "neighbour_ids": np.ascontiguousarray(s.neighbour_ids, dtype=np.int64),
        "held": sorted(s.held),
        "stalled": bool(s.stalled),
        "chosen": sorted(s.chosen),
    } | ({} if s.plan is None else {"plan": np.ascontiguousarray(s.plan, dtype=np.float32)})


def _num(msg: dict[str, Any], key: str, who: str, what: str = "belief") -> float:
    v = msg[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise SummaryError(f"{what} {who}: {key} must be a finite number, got {v!r}")
    return float(v)


def _count(msg: dict[str, Any], key: str, who: str, what: str = "belief") -> int:
    v = msg[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise SummaryError(f"{what} {who}: {key} must be a non-negative integer, got {v!r}")
    return v


def _array(msg: dict[str, Any], key: str, who: str, ndim: int, what: str = "belief") -> np.ndarray:
    v = msg[key]
    if not isinstance(v, np.ndarray):
        raise SummaryError(f"{what} {who}: {key} must be an array, got {type(v).__name__}")
    if v.ndim != ndim:
        raise SummaryError(f"{what} {who}: {key} has shape {v.shape}, expected {ndim} dimensions")
    return v


class Track(NamedTuple):
    """A neighbour's tracked plan, as its `plan` topic sends it: `positions` `(J, 2)` from `t0` every `dt` (the
    sender's clock)."""

    seq: int
    t0: float
    dt: float
    positions: np.ndarray  # J 2, float64
    held: frozenset[int] = frozenset()  # the robots its sender holds as standing (dead or silent ones it avoids)

    def at(self, times: np.ndarray) -> np.ndarray:
        """The plan at `times` (sender's clock), interpolated, its ends held: `(n,) -> (n, 2)`."""
        return interp_path(self.positions, self.t0, self.dt, times)


def decode_track(msg: Any, robot_id: int) -> Track:
    """Check a received `plan` message (`{t0, dt, positions (J, 2), seq}`, optionally `held`: the ids of the
    robots its sender holds as standing) of robot `robot_id`; `SummaryError` says what is wrong."""
    who = f"from robot {robot_id}"
    if not isinstance(msg, dict):
        raise SummaryError(f"plan {who} must be a map, got {type(msg).__name__}")
    missing = [k for k in ("seq", "t0", "dt", "positions") if k not in msg]
    if missing:
        raise SummaryError(f"plan {who} lacks {', '.join(missing)}")
    seq = _count(msg, "seq", who, "plan")
    t0, dt = _num(msg, "t0", who, "plan"), _num(msg, "dt", who, "plan")
    if dt <= 0:
        raise SummaryError(f"plan {who}: dt must be > 0, got {dt}")
    pos = _array(msg, "positions", who, 2, "plan")
    if pos.shape[0] < 1 or pos.shape[1] != 2 or pos.dtype.kind != "f":
        raise SummaryError(f"plan {who} has positions of shape {pos.shape} {pos.dtype}, expected (J, 2) floats")
    if not np.isfinite(pos).all():
        raise SummaryError(f"plan {who}: positions contain NaN or inf")
    return Track(seq, t0, dt, pos.astype(np.float64), _ids(msg, "held", who, "plan"))


def _ids(msg: dict[str, Any], key: str, who: str, what: str) -> frozenset[int]:
    """The optional robot ids under `key` (`held`, `chosen`) of a `plan` or `belief` message (absent: none, as
    from a sender that predates them)."""
    ids = msg.get(key, [])
    if not isinstance(ids, list | tuple) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise SummaryError(f"{what} {who}: {key} must be a list of robot ids (integers), got {ids!r}")
    return frozenset(ids)


def decode(msg: Any, expect_particles: int | None = None) -> BeliefSummary:
    """Check a received belief message and return the summary; `SummaryError` says what is wrong."""
    if not isinstance(msg, dict):
        raise SummaryError(f"belief must be a map, got {type(msg).__name__}")
    missing = [k for k in KEYS if k not in msg]
    rid = msg.get("robot_id")
    who = f"from robot {rid}" if isinstance(rid, int) and not isinstance(rid, bool) else "(no robot id)"
    if missing:
        raise SummaryError(f"belief {who} lacks {', '.join(missing)}")
    for key in ("robot_id", "seq"):
        _count(msg, key, who)
    t0 = _num(msg, "t0", who)
    dt = _num(msg, "dt", who)
    if dt <= 0:
        raise SummaryError(f"belief {who}: dt must be > 0, got {dt}")
    pos = _array(msg, "positions", who, 3)
    m = pos.shape[0]
    if pos.shape[1] < 2 or pos.shape[2] != 2 or m < 1:
        raise SummaryError(f"belief {who} has positions of shape {pos.shape}, expected (M, T+1, 2) with T >= 1")
    if expect_particles is not None and m != expect_particles:
        raise SummaryError(f"belief {who} has {m} particles, expected {expect_particles}")
    log_unary = _array(msg, "log_unary", who, 1)
    if log_unary.shape != (m,):
        raise SummaryError(f"belief {who}: log_unary has shape {log_unary.shape}, expected ({m},)")
    log_in = _array(msg, "log_in", who, 2)
    ids = _array(msg, "neighbour_ids", who, 1)
    k = ids.shape[0]
    if log_in.shape != (k, m):
        raise SummaryError(f"belief {who}: log_in has shape {log_in.shape}, expected ({k}, {m})")
    if ids.dtype.kind not in "iu":
        raise SummaryError(f"belief {who}: neighbour_ids must be integers, got dtype {ids.dtype}")
    if len(set(ids.tolist())) != k:
        raise SummaryError(f"belief {who}: neighbour_ids has duplicates: {ids.tolist()}")
    for key, arr in (("positions", pos), ("log_unary", log_unary), ("log_in", log_in)):
        if arr.dtype.kind != "f":
            raise SummaryError(f"belief {who}: {key} must be floating point, got dtype {arr.dtype}")
    if not np.isfinite(pos).all():
        raise SummaryError(f"belief {who}: positions contain NaN or inf")
    # log values may be -inf (a zero density) but never NaN or +inf: `x < inf` is false exactly for those (one
    # ufunc; np.isposinf is a Python-level wrapper and cost half of this whole check)
    for key, arr in (("log_unary", log_unary), ("log_in", log_in)):
        if not (arr < np.inf).all():
            raise SummaryError(f"belief {who}: {key} contains NaN or +inf")
    plan = msg.get("plan")
    if plan is not None:
        plan = _array(msg, "plan", who, 2)
        if plan.shape != pos.shape[1:] or plan.dtype.kind != "f" or not np.isfinite(plan).all():
            raise SummaryError(
                f"belief {who}: plan must be finite floats of shape {pos.shape[1:]}, got {plan.dtype} {plan.shape}"
            )
        plan = plan.astype(np.float32, copy=False)
    return BeliefSummary(
        int(msg["robot_id"]),
        int(msg["seq"]),
        t0,
        dt,
        pos.astype(np.float32, copy=False),
        log_unary.astype(np.float32, copy=False),
        log_in.astype(np.float32, copy=False),
        ids.astype(np.int64, copy=False),
        _ids(msg, "held", who, "belief"),
        _stalled(msg, who),
        _ids(msg, "chosen", who, "belief"),
        plan,
    )


def _stalled(msg: dict[str, Any], who: str) -> bool:
    """The optional `stalled` flag of a `belief` message (absent: False, as from a sender that predates it)."""
    v = msg.get("stalled", False)
    if not isinstance(v, bool):
        raise SummaryError(f"belief {who}: stalled must be true or false, got {v!r}")
    return v


def align(
    positions: np.ndarray,
    t0_src: float | np.ndarray,
    dt_src: float | np.ndarray,
    t0_dst: float,
    dt_dst: float,
    steps: int,
    extrapolate: bool | np.ndarray = False,
) -> np.ndarray:
    """Resample trajectories sampled at `t0_src + j dt_src` onto `t0_dst + k dt_dst`, k < steps:
    `(..., M, J, 2) -> (..., M, steps, 2)`, with `t0_src`, `dt_src`, `extrapolate` scalars or of shape `(...)`
    (one per leading index, e.g. per neighbour). Linear interpolation; before the first state the first is
    held; past the last state the last is held, or (extrapolate) the last segment's velocity continues (a
    constant-velocity prediction). Where the grids coincide the result equals the input exactly."""
    pos = np.asarray(positions)
    lead, (m, j) = pos.shape[:-3], pos.shape[-3:-1]
    if j < 2:
        raise SummaryError(f"cannot align trajectories with {j} state(s); need at least 2")
    flat = pos.reshape(-1, m, j, 2)  # L M J 2, L = prod(lead)
    n = flat.shape[0]
    t0s = np.broadcast_to(np.asarray(t0_src, dtype=np.float64), lead).reshape(n, 1)  # L 1
    dts = np.broadcast_to(np.asarray(dt_src, dtype=np.float64), lead).reshape(n, 1)  # L 1
    ext = np.broadcast_to(np.asarray(extrapolate, dtype=bool), lead).reshape(n, 1)  # L 1
    tau = np.maximum((t0_dst + dt_dst * np.arange(steps) - t0s) / dts, 0.0)  # L steps: source index
    i0 = np.minimum(np.floor(tau).astype(np.int64), j - 2)  # L steps
    frac = tau - i0  # L steps; > 1 only past the last state
    frac = np.where(ext, frac, np.minimum(frac, 1.0))
    rows = np.arange(n)[:, None]  # L 1
    a = flat[rows, :, i0]  # L steps M 2 (one gather per state index, not per particle)
    b = flat[rows, :, i0 + 1]  # L steps M 2
    out = a + frac[..., None, None].astype(pos.dtype) * (b - a)  # L steps M 2
    return np.ascontiguousarray(out.transpose(0, 2, 1, 3)).reshape(*lead, m, steps, 2)  # ... M steps 2


def is_stale(s: BeliefSummary, now: float, max_age: float, offset: float = 0.0) -> bool:
    """A summary is stale when its first state is older than `max_age` in the receiver's clock.

    `offset` = sender clock - receiver clock (estimated with the bridge's `time` service)."""
    return (now - (s.t0 - offset)) > max_age


def neighbour_data(
    receiver: int,
    summaries: list[BeliefSummary],
    t0: float,
    dt: float,
    horizon: int,
    offsets: list[float] | None = None,
    predict: list[bool] | None = None,
    dtype=np.float32,
) -> NeighbourData:
    """The planner's view of K neighbours' summaries on the receiver's grid `t0 + k dt`, k = 0..horizon.

    For each summary, the row of `log_in` sent by `receiver` is the message the receiver itself sent, which is
    divided out (subtracted in log space by the planner) to form the "all but me" product; a neighbour that has
    not yet heard from the receiver has no such row, and nothing is divided out (zeros).
    """
    k = len(summaries)
    if k == 0:
        return NeighbourData(
            np.zeros((0, 0, horizon + 1, 2), dtype),
            np.zeros((0, 0), dtype),
            np.zeros((0, 0), dtype),
        )
    shapes = {s.positions.shape for s in summaries}
    if len(shapes) != 1:
        raise SummaryError(f"neighbour summaries differ in shape: {sorted(shapes)}; cannot stack them")
    off = np.zeros(k) if offsets is None else np.asarray(offsets, dtype=np.float64)  # K
    ext = np.zeros(k, bool) if predict is None else np.asarray(predict, dtype=bool)  # K
    t0s = np.array([s.t0 for s in summaries]) - off  # K: first-state times in the receiver's clock
    dts = np.array([s.dt for s in summaries])  # K
    stacked = np.stack([s.positions for s in summaries])  # K M J 2
    pos = align(stacked, t0s, dts, t0, dt, horizon + 1, ext)  # K M T+1 2
    total = np.stack([s.log_total for s in summaries])  # K M
    # The divide-out: row of each neighbour's log_in that holds the message from the receiver (zeros if none).
    ids = [s.neighbour_ids for s in summaries]
    mine = np.zeros_like(total)  # K M
    for i, s in enumerate(summaries):  # K is small; this only picks one row per neighbour
        rows = np.nonzero(ids[i] == receiver)[0]
        if rows.size:
            mine[i] = s.log_in[rows[0]]
    return NeighbourData(pos.astype(dtype, copy=False), total.astype(dtype, copy=False), mine.astype(dtype, copy=False))
