"""The traced part of a batch, and its scheduler: chunks, rounds with compaction, sharding.

A vmapped ``while_loop`` runs until its slowest item stops (finished items are frozen, but the
body still computes every item), so a batch costs ``B × max(steps)``. The scheduler keeps that
near ``B × median(steps)``:

1. round 0 initialises and refines every item with a step cap ``round_steps``
   (:func:`jaxcal.calib.core.fit_arrays` with ``LMOptions(max_iter=round_steps)``, run as
   two programs: Zhang's start, then the refine program of step 2 from the default damping,
   so that one LM program per model and size is traced and compiled);
2. the items that stopped on the cap (status ``max_steps``) are gathered into a new, smaller
   batch (*compaction*) and continued from their current θ, R, t and damping state
   (:class:`jaxcal.calib.lm.LMResume`) by :func:`jaxcal.calib.core.refine` for another
   ``round_steps``: a continued item takes the steps an uninterrupted solve would have taken;
3. until none is left or an item has used ``max_iter`` steps in all.

Every batch of a call has the same shape: ``local × devices`` items, with ``local =
min(chunk_size, next power of two ≥ items / devices)``, so a call compiles one start and one
refine program and every device always runs the same program. Filler rows repeat a real item
with zero weights and are discarded.

Sharding: with a :class:`jax.sharding.Mesh`, the batch axis is split over all its devices
(``NamedSharding(mesh, PartitionSpec(axes))``) and the vmapped solver runs under
``jax.shard_map``: each device runs its own while-loop on its own items, with no communication,
so a device stops when its slowest item does, and each item is computed exactly as it would be
on one device: results are bitwise identical for the same per-device batch (``local``), and
equal to rounding otherwise. Under ``jax.distributed`` every process
runs the same scheduler on the same host data (its devices receive their own shards) and gathers
every result (``process_allgather``), so all processes take the same decisions.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxcal import _programs
from jaxcal._small_linalg import has_lapack_calls, lapack_free_tracing
from jaxcal._status import Status
from jaxcal.calib import core, lm, prior
from jaxcal.calib.problem import Padded, next_pow2
from jaxcal.models import LensModel

FIELDS = (
    "theta", "R", "t", "cost", "iterations", "status", "reduced", "residuals",
    "lam", "nu", "dU", "dV",
)
CPU_CHUNK_PER_DEVICE = 16
ACCELERATOR_CHUNK_PER_DEVICE = 1024


def _one_fit(model: LensModel):
    def fit(o, q, w, s, tie, aspect, opts, *scale):
        # scale: the optional coefficient prior's prior_scale (P,) (jaxcal.calib.prior)
        pr = prior.prior_term(scale[0], w) if scale else None
        r = core.fit_arrays(model, o, q, w, s, tie, aspect, opts, prior=pr)
        return tuple(getattr(r, f) for f in FIELDS[:8]) + tuple(r.resume)

    return fit


def _one_init(model: LensModel):
    """Zhang's start of one item (:func:`jaxcal.calib.core.fit_arrays` without its LM) and the
    status it overrides the solver's with (``non_finite``/``degenerate``; -1: none)."""

    def init(o, q, w, s, tie, aspect):
        theta, R, t = core.initialise(model, o, q, w > 0, s)
        theta = core.tie_initial(theta, tie, aspect)
        n_views = jnp.sum(jnp.sum(w > 0, axis=-1) >= 4)
        finite_in = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(o))
        override = jnp.where(~finite_in, Status.non_finite,
                             jnp.where(n_views < 3, Status.degenerate, -1))
        return theta, R, t, override.astype(jnp.int32)

    return init


def _one_refine(model: LensModel):
    def refine(theta, R, t, o, q, w, lam, nu, dU, dV, tie, opts, *scale):
        pr = prior.prior_term(scale[0], w) if scale else None
        r = core.refine(model, theta, R, t, o, q, w, tie, opts, lm.LMResume(lam, nu, dU, dV),
                        prior=pr)
        return (
            r.theta,
            r.R,
            r.t,
            r.cost,
            r.iterations,
            r.status,
            r.reduced,
            r.residuals.reshape(q.shape),
            *r.resume,
        )

    return refine


@functools.cache
def jitted_batch(model: LensModel, kind: str, mesh: Mesh | None, with_prior: bool = False):
    """Jitted vmapped fit (``kind='fit'``), start (``'init'``: :func:`_one_init`) or refine
    (``'refine'``), sharded over ``mesh``; ``with_prior``: one more, unbatched argument, the
    coefficient prior's scale (P,). The scheduler runs ``init`` then ``refine`` (a fit is the
    two: one LM program per model and size to trace and compile, not two)."""
    if kind == "fit":
        fn, in_axes = _one_fit(model), (0, 0, 0, 0, None, None, None)
    elif kind == "init":
        if with_prior:
            raise ValueError("the init program takes no prior")
        fn, in_axes = _one_init(model), (0, 0, 0, 0, None, None)
    else:
        fn, in_axes = _one_refine(model), (0,) * 10 + (None, None)
    in_axes = in_axes + ((None,) if with_prior else ())
    batched = jax.vmap(fn, in_axes=in_axes)
    if mesh is None:
        return jax.jit(batched)
    # shard_map, not a sharded jit: each device runs the while-loop over its own items, with no
    # collective in the loop (the global loop condition would need an all-reduce per step, and
    # the slowest item anywhere would hold every device)
    spec = batch_sharding(mesh).spec
    in_specs = tuple(spec if a == 0 else PartitionSpec() for a in in_axes)
    return jax.jit(
        jax.shard_map(batched, mesh=mesh, in_specs=in_specs, out_specs=spec, check_vma=False)
    )


def _stored(model: LensModel, kind: str, with_prior: bool) -> Callable:
    """The single-device program of :func:`jitted_batch` called through
    :func:`jaxcal._programs.call`: with stored exported programs enabled (the ``jaxcal``
    command), a later process loads it instead of tracing it (the same program, the same
    results); otherwise the jitted function itself."""
    fn = jitted_batch(model, kind, None, with_prior)
    name = _program_name(model, kind, with_prior)

    def call(*args):
        return _programs.call(name, fn, *args)

    return call


def _program_name(model: LensModel, kind: str, with_prior: bool) -> str:
    """The name of a single-device batch program among the stored programs."""
    return f"batch {kind} {model!r}" + (" prior" if with_prior else "")


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """The leading (batch) axis split over every axis of ``mesh``."""
    return NamedSharding(mesh, PartitionSpec(tuple(mesh.axis_names)))


def _put(x: np.ndarray, sharding: NamedSharding | None):
    """``x`` for a program call: as it is without a sharding (the call transfers it; an
    eager ``jnp.asarray`` would trace, lower and look up a small program per shape and dtype
    in every process), else laid out over ``sharding``'s devices."""
    if sharding is None:
        return np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _get(x) -> np.ndarray:
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def default_chunk_size(mesh: Mesh | None) -> int:
    """Items per device per batch: small on CPU (the cost of a batch grows with its size, and
    memory traffic with it), large on accelerators (a batch costs about the same until the
    device is full)."""
    devices = list(mesh.devices.flat) if mesh is not None else [jax.devices()[0]]
    return CPU_CHUNK_PER_DEVICE if devices[0].platform == "cpu" else ACCELERATOR_CHUNK_PER_DEVICE


@dataclasses.dataclass
class State:
    """Per-item solver state on the host (one row per fit-ready item)."""

    theta: np.ndarray
    R: np.ndarray
    t: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    status: np.ndarray
    reduced: np.ndarray
    residuals: np.ndarray
    rounds: np.ndarray
    lam: np.ndarray  # damping state to continue with (lm.LMResume)
    nu: np.ndarray
    dU: np.ndarray
    dV: np.ndarray

    @classmethod
    def empty(cls, n: int, P: int, V: int, N: int) -> State:
        nan = np.nan
        return cls(
            np.full((n, P), nan),
            np.full((n, V, 3, 3), nan),
            np.full((n, V, 3), nan),
            np.full(n, nan),
            np.zeros(n, np.int64),
            np.full(n, Status.max_steps, np.int64),
            np.full((n, P, P), nan),
            np.full((n, V, N, 2), nan),
            np.zeros(n, np.int64),
            np.full(n, nan),
            np.full(n, nan),
            np.full((n, P), nan),
            np.full((n, V, 6), nan),
        )


@dataclasses.dataclass
class RoundStats:
    round: int
    step_cap: int
    items: int
    batches: int
    batch_size: int
    max_steps: int  # longest item of the round: LM steps + polishing steps (loop bodies run)
    paid_item_steps: int  # Σ over batches of batch size × its longest item (the work done)
    time_s: float


def _jax_version() -> tuple[int, ...]:
    parts = []
    for p in jax.__version__.split(".")[:3]:
        digits = "".join(c for c in p if c.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


@functools.cache
def lapack_free(model: LensModel, V: int, N: int, P: int) -> bool:
    """Whether the batch programs of ``model`` at padded size (V, N) call no LAPACK kernel
    (:mod:`jaxcal._small_linalg`; the fit and refine programs share the solver)."""
    f64 = jnp.float64
    spec = jax.ShapeDtypeStruct
    opts = lm.LMOptions(
        *(spec((), jnp.int32 if k == "max_iter" else f64) for k in lm.LMOptions._fields)
    )
    with lapack_free_tracing():
        lowered = _lower_fit(model, V, N, P, opts)
    return not has_lapack_calls(lowered.as_text())


def _lower_fit(model, V, N, P, opts):
    f64 = jnp.float64
    spec = jax.ShapeDtypeStruct
    return jitted_batch(model, "fit", None).lower(
        spec((1, V, N, 3), f64), spec((1, V, N, 2), f64), spec((1, V, N), f64),
        spec((1, 2), f64), spec((P, P), f64), spec((), f64), opts,
    )


def spmd_safe(mesh: Mesh, program_lapack_free: bool = False) -> bool:
    """Whether the mesh's devices may run one SPMD program concurrently.

    Not on CPU with several devices in one process under jaxlib < 0.11.2 when the program calls
    LAPACK: its batched LAPACK kernels (``ParallelBatchMap``) block a thread of XLA:CPU's
    intra-op pool while waiting for sub-tasks queued on the same pool, and several (fake)
    devices inside LAPACK calls at once exhaust the pool and deadlock (seen here with 4 fake
    devices on 2 cores). The calibration programs have no LAPACK call (:func:`lapack_free`).
    """
    devices = list(mesh.devices.flat)
    if devices[0].platform != "cpu" or program_lapack_free:
        return True
    local = [d for d in devices if d.process_index == jax.process_index()]
    return len(local) <= 1 or _jax_version() >= (0, 11, 2)


def _per_device(
    fn: Callable, sharding: NamedSharding, n_batched: int, concurrent: bool = False
) -> Callable:
    """Run ``fn`` (a single-device jitted batch function) on each addressable shard and assemble
    the outputs into arrays with ``sharding``: at once on every device (``concurrent``) or in
    turn on the first (the fallback of :func:`spmd_safe`). Each shard is computed by the same
    program as a single-device run of the same batch."""

    def run(*args):
        batched, rest = args[:n_batched], args[n_batched:]
        shards = [{sh.device: sh.data for sh in a.addressable_shards} for a in batched]
        devices = list(sharding.addressable_devices_indices_map(batched[0].shape))
        if concurrent:
            # each device runs the single-device program on its shard, all dispatched before
            # any is awaited: the devices compute at once, each item exactly as on one device
            outs = [fn(*(s[d] for s in shards), *(jax.device_put(x, d) for x in rest))
                    for d in devices]
        else:
            # all shards run on the first local device, one after the other, so the program
            # compiles once; each result then moves to its own device
            outs = []
            for d in devices:
                out = fn(*(jax.device_put(s[d], devices[0]) for s in shards), *rest)
                outs.append(jax.device_put(jax.block_until_ready(out), d))
        leaves = []
        for k in range(len(outs[0])):
            local_shape = outs[0][k].shape
            shape = (local_shape[0] * sharding.mesh.size,) + local_shape[1:]
            leaves.append(
                jax.make_array_from_single_device_arrays(shape, sharding, [o[k] for o in outs])
            )
        return tuple(leaves)

    return run


def _programs_for(model, mesh, sharding, size, with_prior):
    """The start and refine programs of a run, and whether they run per device
    (:func:`_per_device`: on a CPU mesh)."""
    if mesh is None:
        return _stored(model, "init", False), _stored(model, "refine", with_prior), False
    if list(mesh.devices.flat)[0].platform == "cpu":
        concurrent = spmd_safe(mesh, lapack_free(model, *size))
        start = _per_device(jitted_batch(model, "init", None), sharding, 4, concurrent)

        def init(*args):  # XLA:CPU with several devices: no launch over a running one
            return jax.block_until_ready(start(*args))

        refine = _per_device(
            jitted_batch(model, "refine", None, with_prior), sharding, 10, concurrent
        )
        return init, refine, True
    return jitted_batch(model, "init", mesh), jitted_batch(model, "refine", mesh, with_prior), False


def _fresh_damping(B: int, P: int, V: int) -> tuple[np.ndarray, ...]:
    """The resume state (λ, ν, dU, dV) of a solve from the default damping: ``lambda0``,
    ν = 2 and zero running maxima. Round 0 is :func:`jaxcal.calib.core.fit_arrays` run as
    Zhang's start and then the refine program from this state (the same steps)."""
    lam0 = float(lm.LMOptions().lambda0)
    return np.full(B, lam0), np.full(B, 2.0), np.zeros((B, P)), np.zeros((B, V, 6))


def _override_status(host: list[np.ndarray], override: np.ndarray) -> list[np.ndarray]:
    """``fit_arrays``' status: non-finite data or fewer than 3 views override the solver's."""
    k = FIELDS.index("status")
    host = list(host)
    host[k] = np.where(override >= 0, override, host[k]).astype(host[k].dtype)
    return host


def _options(k: int) -> lm.LMOptions:
    d = lm.LMOptions(max_iter=int(k))._asdict()
    return lm.LMOptions(**{f: np.asarray(v) for f, v in d.items()})


def local_batch(n: int, chunk_size: int, ndev: int = 1) -> int:
    """Items per device in every batch of a call fitting ``n`` items (module docstring)."""
    return min(chunk_size, next_pow2(math.ceil(n / ndev)))


def _warm_args(kind: str, tie: np.ndarray, V: int, N: int, B: int,
               prior_scale: np.ndarray | None) -> tuple:
    """The arguments :func:`warm_up` calls the program ``kind`` with: a batch of ``B``
    zero-weight items padded to (V, N) (the shapes and types of :func:`run`'s calls)."""
    P = tie.shape[0]
    tie_d, aspect_d = _put(np.asarray(tie, np.float64), None), _put(np.asarray(1.0), None)
    o, q, w = np.zeros((B, V, N, 3)), np.zeros((B, V, N, 2)), np.zeros((B, V, N))
    if kind == "init":
        return o, q, w, np.ones((B, 2)), tie_d, aspect_d
    extra = () if prior_scale is None else (_put(np.asarray(prior_scale, np.float64), None),)
    R = np.broadcast_to(np.eye(3), (B, V, 3, 3)).copy()
    opts = jax.tree_util.tree_map(lambda x: _put(x, None), _options(1))
    return (np.zeros((B, P)), R, np.zeros((B, V, 3)), o, q, w, *_fresh_damping(B, P, V),
            tie_d, opts, *extra)


def warm_up(
    model: LensModel,
    kinds: tuple[str, ...],
    tie: np.ndarray,
    V: int,
    N: int,
    B: int,
    prior_scale: np.ndarray | None = None,
) -> None:
    """Compile (or load) the single-device programs ``kinds`` (``"init"``, ``"refine"``) of a
    run whose batches hold ``B`` items padded to (V, N), by calling them as :func:`run` does on
    a batch of zero-weight items (one LM step). With a persistent compilation cache or stored
    programs (:mod:`jaxcal._programs`) shared with other processes, those then load them
    instead of compiling them: the worker processes split the compilation of a cold start
    (:mod:`jaxcal.batch.workers`)."""
    with lapack_free_tracing():
        with_prior = prior_scale is not None
        P = tie.shape[0]
        init, refine, _ = _programs_for(model, None, None, (V, N, P), with_prior)
        if "init" in kinds:
            jax.block_until_ready(init(*_warm_args("init", tie, V, N, B, prior_scale)))
        if "refine" in kinds:
            jax.block_until_ready(refine(*_warm_args("refine", tie, V, N, B, prior_scale)))


def programs_stored(
    model: LensModel,
    kinds: tuple[str, ...],
    tie: np.ndarray,
    V: int,
    N: int,
    B: int,
    prior_scale: np.ndarray | None = None,
) -> bool:
    """Whether the stored programs (:mod:`jaxcal._programs`, when enabled) already hold the
    single-device programs ``kinds`` of a run at (V, N) with ``B`` items per batch: a later
    process then loads them, and nothing is left to share out (:mod:`jaxcal.batch.workers`).
    False when programs are not stored, or on any doubt (a wrong False costs a wait, never a
    result)."""
    if not _programs.enabled():
        return False
    try:
        with_prior = prior_scale is not None
        for kind in kinds:
            args = _warm_args(kind, tie, V, N, B, prior_scale)
            name = _program_name(model, kind, with_prior and kind == "refine")
            if not _programs._program_path(_programs._state["dir"], name, args).exists():
                return False
    except Exception:  # noqa: BLE001 - the layout of the stored programs changed: assume not
        return False
    return True


def run(model: LensModel, *args, **kwargs) -> tuple[State, list[RoundStats]]:
    """Fit every item of ``data`` (see the module docstring); returns the state and round stats.

    The batch programs are traced without LAPACK calls (:mod:`jaxcal._small_linalg`), on one
    device as on several, so that every device of a CPU mesh can run its shard at once and
    an item's result does not depend on the device count.
    """
    with lapack_free_tracing():
        return _run(model, *args, **kwargs)


def _run(
    model: LensModel,
    data: Padded,
    tie: np.ndarray,
    *,
    max_iter: int,
    round_steps: int | None,
    chunk_size: int,
    mesh: Mesh | None,
    on_done: Callable[[int], None] | None = None,
    prior_scale: np.ndarray | None = None,
) -> tuple[State, list[RoundStats]]:
    """Fit every item of ``data`` (see the module docstring); returns the state and round stats.

    ``round_steps=None`` turns compaction off: one round with the cap ``max_iter``.
    ``prior_scale`` (P,): the coefficient prior of :mod:`jaxcal.calib.prior` (None: none).
    """
    with_prior = prior_scale is not None
    n, V, N = data.w.shape
    P = tie.shape[0]
    state = State.empty(n, P, V, N)
    ndev = 1 if mesh is None else mesh.size
    devices = [jax.devices()[0]] if mesh is None else list(mesh.devices.flat)
    pipelined = devices[0].platform != "cpu"
    sharding = None if mesh is None else batch_sharding(mesh)
    # one batch shape for the whole call: every device always runs the same program on
    # `local` items, so an item's result does not depend on the device count or its neighbours
    local = local_batch(n, chunk_size, ndev)
    B = local * ndev
    # on CPU meshes (fake devices of one host) each device runs the single-device program on
    # its shard: results are then bitwise those of one device; at once when the program has no
    # LAPACK call (see spmd_safe), otherwise in turn
    init, refine, per_device = _programs_for(model, mesh, sharding, (V, N, P), with_prior)
    rep = None if (mesh is None or per_device) else NamedSharding(mesh, PartitionSpec())
    tie_d = _put(np.asarray(tie, np.float64), rep)
    extra = (_put(np.asarray(prior_scale, np.float64), rep),) if with_prior else ()
    aspect_d = _put(np.asarray(1.0), rep)
    step_cap = max_iter if round_steps is None else min(round_steps, max_iter)
    todo = np.arange(n)
    stats: list[RoundStats] = []
    r = 0
    while todo.size:
        t0 = time.perf_counter()
        opts = jax.tree_util.tree_map(lambda x: _put(x, rep), _options(step_cap))
        batches = [todo[i : i + B] for i in range(0, todo.size, B)]
        paid = 0
        max_steps = 0

        def launch(idx, r=r, opts=opts):
            rows = np.concatenate([idx, np.full(B - idx.size, idx[0])])
            wmask = np.zeros((B, 1, 1))
            wmask[: idx.size] = 1.0
            o, q = _put(data.o[rows], sharding), _put(data.q[rows], sharding)
            w = _put(data.w[rows] * wmask, sharding)
            if r == 0:
                theta, R, t, override = init(o, q, w, _put(data.size[rows], sharding), tie_d,
                                             aspect_d)
                damping = [_put(x, sharding) for x in _fresh_damping(B, P, V)]
                return refine(theta, R, t, o, q, w, *damping, tie_d, opts, *extra), override
            out = refine(
                _put(state.theta[rows], sharding),
                _put(state.R[rows], sharding),
                _put(state.t[rows], sharding),
                o,
                q,
                w,
                _put(state.lam[rows], sharding),
                _put(state.nu[rows], sharding),
                _put(state.dU[rows], sharding),
                _put(state.dV[rows], sharding),
                tie_d,
                opts,
                *extra,
            )
            return out, None

        def collect(idx, launched, r=r):
            nonlocal paid, max_steps
            out, override = launched
            host = [_get(x)[: idx.size] for x in out]
            if override is not None:
                host = _override_status(host, _get(override)[: idx.size])
            for f, v in zip(FIELDS, host, strict=True):
                if f == "iterations":
                    getattr(state, f)[idx] += v
                else:
                    getattr(state, f)[idx] = v
            state.rounds[idx] += 1
            steps = int(np.max(host[FIELDS.index("iterations")])) + lm.N_POLISH
            paid += B * steps
            max_steps = max(max_steps, steps)
            if on_done is not None:
                st = host[FIELDS.index("status")]
                on_done(int(np.sum(st != Status.max_steps)))

        # on an accelerator, one batch in flight while the previous one is copied back (JAX
        # dispatches asynchronously); on CPU the host work would compete for the same cores,
        # and XLA:CPU with several (fake) devices can hang when a launch overlaps a running one
        pending = None
        for idx in batches:
            out = launch(idx)
            if not pipelined:
                collect(idx, out)
                continue
            if pending is not None:
                collect(*pending)
            pending = (idx, out)
        if pending is not None:
            collect(*pending)
        stats.append(
            RoundStats(
                r,
                step_cap,
                int(todo.size),
                len(batches),
                B,
                max_steps,
                paid,
                time.perf_counter() - t0,
            )
        )
        maxed = state.status[todo] == Status.max_steps
        more = maxed & (state.iterations[todo] < max_iter) & (round_steps is not None)
        if on_done is not None and np.any(maxed & ~more):
            on_done(int(np.sum(maxed & ~more)))
        todo = todo[more]
        if not todo.size:
            break
        step_cap = int(min(round_steps, np.min(max_iter - state.iterations[todo])))
        r += 1
    return state, stats
